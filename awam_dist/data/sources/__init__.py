"""Readers that turn recorded episodes into :class:`awam_dist.data.clips.Episode` objects: simulators (MetaWorld),
robot data sets (LeRobot) and human video (EPIC VISOR, Ego4D FHO, HOI4D, H2O, MECCANO, the generic format)."""
