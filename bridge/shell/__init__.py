"""The imperative shell shared by the node processes: common flags, signals and liveliness
(:mod:`.node`), the launcher (:mod:`.launch`), scheduling priority (:mod:`.sched`) and the persisted
E-stop latch (:mod:`.estop_latch`)."""
