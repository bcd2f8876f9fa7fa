"""cellctl's own UR driver: RTDE codec and client, control program, Dashboard client, URBackend (docs/driver.md)."""
