"""Everything CAN: the DBC codec with counters and checksums (:mod:`.codec`, :mod:`.crc`), opening a
bus from a spec (:mod:`.bus`), the zenoh-carried virtual bus (:mod:`.zenoh_bus`, python-can interface
``zenoh``) and the candump log format (:mod:`.candump`)."""
