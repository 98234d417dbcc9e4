"""Dynamics models, one file each (like ArduPilot's SIM_Plane / SIM_Multicopter)."""
