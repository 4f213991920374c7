"""MAVLink: the drone backend for PX4 and ArduPilot vehicles, and a vehicle emulator to test it."""
