"""The onboard flight service: asyncio daemon, MAVLink, depth ingest, telemetry, persistence."""
