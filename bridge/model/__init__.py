"""The shared model of the robot and its messages: what every process agrees on without I/O.

Vehicle description (:mod:`.vehicle`), wheel kinematics (:mod:`.kinematics`), SE(2) geometry
(:mod:`.se2`), maps and poses (:mod:`.maps`, :mod:`.poses`), message schemas (:mod:`.messages`) and
the planner's output type (:mod:`.trajectory`). Pure Python + numpy: nothing here opens a socket.
"""
