"""Run logs (MCAP): the Foxglove schemas, the writer, the reader (truncated files too), a synthetic log."""
