"""Designing a mission before it flies, and checking the design after: the gate (:mod:`.gate`:
sigma*, the controller classes, the certificate), the sampled loop's prediction
(:mod:`.sampled`), the phase predictions (:mod:`.predict`), the pooled fit of a swarm's logs
(:mod:`.pooled_fit`) and the robustness flights beside the design (:mod:`.robustness`). Below it:
:mod:`ground_station.analysis` and the mission model (:mod:`ground_station.mission`,
:mod:`ground_station.generate`, :mod:`ground_station.summary`)."""
