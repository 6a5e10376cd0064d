"""`Variables`: the description of a factored latent state, shared by every encoder and by ECL.

A state is d variables. Each is continuous (`dim` real values) or categorical (`classes` classes)
and belongs to a `group` (an object, or an IFactor block). Encoders turn observations into the
*padded encoding* of the variables, a tensor (..., d, P) with P = `Variables.width`:

    categorical variable i: one-hot over its first `classes[i]` slots, zeros after
    continuous variable i:  its `dims[i]` values in the first slots, zeros after

The identity encoder (state envs) and the IFactor encoder (pixels) both produce this, so code that
consumes latents never knows where they came from.
"""

from __future__ import annotations

from dataclasses import dataclass
from typing import Any

import numpy as np

KINDS = ("continuous", "categorical")


@dataclass(frozen=True)
class Variable:
    name: str
    kind: str  # "continuous" | "categorical"
    classes: int = 0  # categorical: number of classes (>= 2); continuous: 0
    dim: int = 1  # continuous: number of values; categorical: 1 (stored as its class index)
    group: str = ""

    def __post_init__(self):
        if self.kind not in KINDS:
            raise ValueError(f"variable {self.name!r}: kind {self.kind!r} is not one of {', '.join(KINDS)}")
        if self.kind == "categorical" and (self.classes < 2 or self.dim != 1):
            raise ValueError(f"categorical variable {self.name!r} needs classes >= 2 and dim 1, "
                             f"got classes={self.classes}, dim={self.dim}")
        if self.kind == "continuous" and self.dim < 1:
            raise ValueError(f"continuous variable {self.name!r} needs dim >= 1, got {self.dim}")

    @property
    def categorical(self) -> bool:
        return self.kind == "categorical"

    @property
    def width(self) -> int:
        """Entries of this variable in the padded encoding: one-hot size or number of values."""
        return self.classes if self.categorical else self.dim

    @classmethod
    def from_dict(cls, d: dict[str, Any]) -> Variable:
        missing = [k for k in ("name", "kind") if k not in d]
        if missing:
            raise ValueError(f"variable description {d!r} lacks {', '.join(missing)}")
        kind = d["kind"]
        return cls(name=str(d["name"]), kind=kind, classes=int(d.get("classes", 0) or 0),
                   dim=int(d.get("dim", 1)), group=str(d.get("group") or d["name"]))

    def to_dict(self) -> dict[str, Any]:
        return {"name": self.name, "kind": self.kind, "classes": self.classes, "dim": self.dim,
                "group": self.group}


class Variables:
    """An ordered tuple of `Variable`s with the index arrays models need (numpy, shape (d,))."""

    def __init__(self, items):
        self.items: tuple[Variable, ...] = tuple(items)
        if not self.items:
            raise ValueError("Variables needs at least one variable")
        names = [v.name for v in self.items]
        dup = sorted({n for n in names if names.count(n) > 1})
        if dup:
            raise ValueError(f"duplicate variable names: {', '.join(dup)}")
        self.names: list[str] = names
        self.kinds: list[str] = [v.kind for v in self.items]
        self.groups: list[str] = [v.group for v in self.items]
        self.is_categorical = np.array([v.categorical for v in self.items], bool)  # (d,)
        self.classes = np.array([v.classes for v in self.items], np.int64)  # (d,) 0 if continuous
        self.dims = np.array([v.dim for v in self.items], np.int64)  # (d,) entries in the raw vector
        self.widths = np.array([v.width for v in self.items], np.int64)  # (d,) entries in the encoding
        self.offsets = np.concatenate([[0], np.cumsum(self.dims)[:-1]]).astype(np.int64)  # raw start
        self.raw_dim = int(self.dims.sum())  # length of the raw vector (class index per categorical)
        self.width = int(self.widths.max())  # P, the padded encoding width

    @classmethod
    def from_dicts(cls, dicts) -> Variables:
        """From env-style dicts (`envs.base.categorical/continuous`)."""
        return cls(Variable.from_dict(d) for d in dicts)

    def to_dicts(self) -> list[dict[str, Any]]:
        return [v.to_dict() for v in self.items]

    def __len__(self) -> int:
        return len(self.items)

    def __iter__(self):
        return iter(self.items)

    def __getitem__(self, i: int) -> Variable:
        return self.items[i]

    def __eq__(self, other) -> bool:
        return isinstance(other, Variables) and self.items == other.items

    def __repr__(self) -> str:
        parts = [f"{v.name}:{'cat' + str(v.classes) if v.categorical else 'cont' + str(v.dim)}" for v in self]
        return f"Variables({', '.join(parts)})"

    @property
    def categorical_indices(self) -> np.ndarray:
        return np.flatnonzero(self.is_categorical)

    @property
    def continuous_indices(self) -> np.ndarray:
        return np.flatnonzero(~self.is_categorical)

    def group_indices(self) -> dict[str, list[int]]:
        out: dict[str, list[int]] = {}
        for i, g in enumerate(self.groups):
            out.setdefault(g, []).append(i)
        return out
