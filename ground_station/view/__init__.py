"""What people look at: the 3D scene (:mod:`.scene`), the live Foxglove server (:mod:`.live`),
the replay of a run (:mod:`.replay`), the Foxglove layout (:mod:`.layout`), the mission figures
(:mod:`.figures`), the terminal progress (:mod:`.progress`) and ``tiltswarm report``
(:mod:`.report`). It reads records and logs; it runs nothing. Below it: the design, the mission
model and the analysis."""
