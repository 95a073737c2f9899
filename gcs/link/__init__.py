"""Vehicle links: MAVSDK (MAVLink) and fakes for tests, and fleet-wide operations. Fleet ENU in, each vehicle's NED out."""
