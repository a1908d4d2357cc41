"""Experiments: the resumable grid harness (:mod:`.harness`), its report (:mod:`.report`) and
their interval arithmetic (:mod:`.stats`)."""
