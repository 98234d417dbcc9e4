"""sitl_stub: a MAVLink kinematic UAV simulator that real clients (MAVSDK, MAVProxy) accept.

It knows nothing of the guidance: the companion package may import its dynamics models
(one model of the airframe, two faces), never the other way round.
"""
