"""Unit conversions, in one place: JSBSim works in feet, knots and slugs; the bus, MAVLink and
X-Plane Connect speak metres and metres per second. Nothing here loads JSBSim, so the adapters
that only talk to the bus can import it."""

FPS_PER_KT = 1.6878098571011957  # feet per second in one knot (1852 m / 3600 s / 0.3048)
M_PER_FT = 0.3048
MPS_PER_KT = FPS_PER_KT * M_PER_FT
