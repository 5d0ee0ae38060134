"""Zenoh: the session configuration (:mod:`.session`), the key expressions (:mod:`.topics`) and the
CAN ⇄ zenoh mirror (:mod:`.mirror`)."""
