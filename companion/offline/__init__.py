"""Offline tools: the closed-loop simulator on sitl_stub's airframe models (simulate,
airframe, formation_flight), sweeps and feasibility curves (analysis), the formation `plan` /
`simulate` commands (formation_cli), tlog replay (replay, replay_formation) and Monte Carlo
campaigns (montecarlo/). Nothing here opens a MAVLink link to a vehicle."""
