"""The ground station that flies: its MAVLink links (:mod:`.vehicle_link`, :mod:`.station`), the
per-agent nodes (:mod:`.node`), the supervisor (:mod:`.supervisor`), the shard and the
coordinator (:mod:`.shard`, :mod:`.coordinator`), the drivers that own time
(:mod:`.drivers`), the machine's capacity (:mod:`.capacity`), ``tiltswarm up`` (:mod:`.up`) and
the identification flight (:mod:`.excite`). It uses every package below it: the view (to show
itself live), the design, the mission model and the analysis."""
