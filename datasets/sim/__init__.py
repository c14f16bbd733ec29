"""Deterministic simulated worlds, ``sim:<preset>`` (docs/simulation.md).

- :mod:`.world`: landmark layouts and ground-truth trajectories of the presets' worlds;
- :mod:`.sensor`: detector, classifier and odometry noise models;
- :mod:`.simulate`: vectorised generation of odometry and detections (:class:`SimLog`);
- :mod:`.presets`: the named presets, their typed parameters, ``open_preset``/``list_presets``.
"""
