"""Pure algorithms: formations, target assignment, DMPC. No I/O, no asyncio, no MAVLink."""
