"""What crosses process boundaries in the C-AWS stack.

Vehicle description, kinematics, message schemas and zenoh keys, the zenoh session configuration,
CAN bus opening (including the zenoh-carried virtual bus), the DBC codec, the CAN⇄zenoh mirror and
the launcher. Nothing here imports :mod:`vcu`, :mod:`planner` or :mod:`sim`.
"""

__version__ = "0.1.0"
