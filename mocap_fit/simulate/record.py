"""Ground-truth records saved as compressed npz, one array per dataclass field."""

from __future__ import annotations

import numpy as np


class NpzRecord:
    """Mixin for array dataclasses: ``save(path)`` and ``Class.load(path)``. A field that is None
    is not saved, and a field missing from the file takes its default (files written before the
    field was added)."""

    def save(self, path) -> None:
        np.savez_compressed(path, **{k: getattr(self, k) for k in self.__dataclass_fields__
                                     if getattr(self, k) is not None})

    @classmethod
    def load(cls, path):
        with np.load(path) as d:
            return cls(**{k: d[k] for k in cls.__dataclass_fields__ if k in d.files})
