"""Frames through the detector: the per-frame body of the detect stage (:mod:`.detector`) and
the worker processes that run it for ``fieldeval run LOG -j N`` (:mod:`.workers`). Neither
imports pandas or the log readers, so that a worker starts in a fraction of a second."""
