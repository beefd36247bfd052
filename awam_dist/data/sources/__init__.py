"""Readers that turn recorded episodes (simulators, public data sets) into :class:`awam_dist.data.clips.Episode` objects."""
