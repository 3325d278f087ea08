"""qpsfly: fast and safe aerial payload transport by one quadcopter over a city.

The system of El Asslouj, Uppaluru and Rastgoftar, "Fast and Safe Aerial Payload
Transport in Urban Areas", built as a MAVLink-connected flight-stack prototype.
"""

__version__ = "0.1.0"
