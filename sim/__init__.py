"""The SITL vehicle: a MAVLink 2 endpoint around the qpsfly dynamics and controller core."""
