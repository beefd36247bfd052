"""A robot source's state and action layouts: which of its dimensions fill which model dimensions, converted how, and
which model dimensions stay padded (docs/data.md "Robot layouts").

Robot data sets differ in what their vectors hold (joint or end-effector, quaternion or Euler, one arm or two,
gripper first or last). A :class:`VectorLayout` maps one source vector (``observation.state`` or ``action`` of a
LeRobot data set, say) into the model's ``state_dim`` / ``action_dim`` vector. It is written as a comma-separated
list of items that fill the model's dimensions in order; whatever the items leave at the end is padding (zero, and
``valid`` False there):

- ``NAME``: the source dimension of that name (LeRobot's ``info.json`` ``names`` of the feature);
- ``INDEX`` or ``A:B``: a source dimension by index, or the indices A..B-1;
- ``euler(Q1,Q2,Q3,Q4)``: a unit quaternion held in four source dimensions, scalar last (x, y, z, w: the order of
  ``scipy.spatial.transform.Rotation.from_quat``), as three extrinsic x-y-z Euler angles in radians (3 model dims);
- ``quat(E1,E2,E3)``: three extrinsic x-y-z Euler angles (radians) as a quaternion, x, y, z, w (4 model dims); a
  quaternion's sign is chosen with w >= 0, so one rotation has one code;
- ``gripper(ITEM,CLOSED,OPEN)``: one dimension whose value CLOSED means closed and OPEN open, mapped linearly so that
  closed is 0 and open is 1 (either order; values beyond are extrapolated, not clipped);
- ``delta(ITEM,STATE)`` (actions only): absolute end-effector targets made relative to the robot's state, openpi's
  ``DeltaActions``: every step of a clip's action chunk minus the state at the clip's current frame. ITEM (action)
  and STATE (state) are names, indices or slices of equal length, paired in order; the model dimension is plain
  subtraction (for a rotation, component by component, as openpi does). The inverse adds the robot's current
  state back (openpi's ``AbsoluteActions``), so the policy needs the state it was asked with.

Items inside ``euler``, ``quat``, ``gripper`` and ``delta`` are names, indices or slices; no source dimension may be
read twice. The empty layout (``None``) is the identity of
a source no wider than the model. :meth:`VectorLayout.invert` maps a model vector back to the source's own layout
(the policy's reply to that robot): every converted item is converted back; source dimensions that no item reads come
back as 0.

Rotations and their conversions come from scipy's ``Rotation`` (a well-tested implementation of the conventions
named above) rather than hand-written formulas; scipy is imported only where a layout converts a rotation (the
``build`` extra installs it; a policy server needs it only for such a layout).
"""

from __future__ import annotations

import re
from collections.abc import Sequence
from dataclasses import dataclass

import numpy as np

KINDS = {"dim": (1, 1), "euler": (4, 3), "quat": (3, 4), "gripper": (1, 1), "delta": (1, 1)}  # (source, model dims)
CONVERSIONS = ("euler", "quat", "gripper", "delta")
EULER = "xyz"  # extrinsic x-y-z, radians


class LayoutError(ValueError):
    """A layout that does not parse, names what the source lacks, or does not fit the model."""


JOINTS = re.compile(r"joint", re.IGNORECASE)


def joint_space(names: Sequence[str] | None) -> bool:
    """Whether a vector's declared dimension names say joint positions (no declared transform maps them to an
    end-effector pose: that is the robot's forward kinematics)."""
    return bool(names) and any(JOINTS.search(n) for n in names)


@dataclass(frozen=True)
class Item:
    """One item of a layout: its kind, the source dimensions it reads, and its arguments (gripper: closed, open;
    delta: the state dimension it is relative to)."""

    kind: str
    source: tuple[int, ...]
    args: tuple[float, ...] = ()

    @property
    def width(self) -> int:
        return KINDS[self.kind][1]


def _split(spec: str) -> list[str]:
    """Top-level comma-separated parts of ``spec`` (commas inside parentheses stay with their item)."""
    parts, depth, current = [], 0, ""
    for ch in spec:
        if ch == "," and depth == 0:
            parts.append(current.strip())
            current = ""
            continue
        depth += (ch == "(") - (ch == ")")
        if depth < 0:
            raise LayoutError(f"unbalanced ')' in layout '{spec}'")
        current += ch
    if depth:
        raise LayoutError(f"unbalanced '(' in layout '{spec}'")
    parts.append(current.strip())
    if any(not p for p in parts):
        raise LayoutError(f"empty item in layout '{spec}'")
    return parts


def _indices(token: str, names: Sequence[str] | None, source_dim: int, what: str) -> list[int]:
    if re.fullmatch(r"\d+", token):
        index = int(token)
        if index >= source_dim:
            raise LayoutError(f"{what}: index {index} is beyond the source's {source_dim} dimensions")
        return [index]
    if m := re.fullmatch(r"(\d+):(\d+)", token):
        a, b = int(m[1]), int(m[2])
        if not a < b <= source_dim:
            raise LayoutError(f"{what}: slice {token} is not within the source's {source_dim} dimensions")
        return list(range(a, b))
    if names is not None and token in names:
        return [list(names).index(token)]
    known = f"names: {', '.join(names)}" if names else "the source declares no dimension names: use indices"
    raise LayoutError(f"{what}: '{token}' is neither an index, a slice A:B nor a dimension name ({known})")


def _item(part: str, names, source_dim: int, what: str, reference: tuple[int, Sequence[str] | None] | None
          ) -> list[Item]:
    m = re.fullmatch(r"(\w+)\((.*)\)", part)
    if m is None:
        return [Item("dim", (i,)) for i in _indices(part, names, source_dim, what)]
    kind, inner = m[1], _split(m[2])
    if kind not in CONVERSIONS:
        raise LayoutError(f"{what}: unknown conversion '{kind}' ({', '.join(CONVERSIONS)})")
    if kind == "delta":
        if reference is None:
            raise LayoutError(f"{what}: delta(ITEM,STATE) is an action item (the action relative to the state)")
        if len(inner) != 2:
            raise LayoutError(f"{what}: delta(ITEM,STATE) takes 2 arguments, got '{part}'")
        action = _indices(inner[0], names, source_dim, what)
        state = _indices(inner[1], reference[1], reference[0], f"{what}: delta's state")
        if len(action) != len(state):
            raise LayoutError(f"{what}: delta(ITEM,STATE) pairs {len(action)} action dimension(s) with {len(state)} "
                              f"state dimension(s) in '{part}'; they must pair one to one")
        return [Item("delta", (a,), (s,)) for a, s in zip(action, state)]
    if kind == "gripper":
        if len(inner) != 3:
            raise LayoutError(f"{what}: gripper(ITEM,CLOSED,OPEN) takes 3 arguments, got '{part}'")
        index = _indices(inner[0], names, source_dim, what)
        if len(index) != 1:
            raise LayoutError(f"{what}: gripper(ITEM,CLOSED,OPEN) reads one source dimension, got '{inner[0]}'")
        try:
            closed, opened = float(inner[1]), float(inner[2])
        except ValueError:
            raise LayoutError(f"{what}: gripper's CLOSED and OPEN must be numbers, got '{part}'") from None
        if closed == opened:
            raise LayoutError(f"{what}: gripper's CLOSED and OPEN must differ, got '{part}'")
        return [Item("gripper", tuple(index), (closed, opened))]
    source = [i for token in inner for i in _indices(token, names, source_dim, what)]
    if len(source) != KINDS[kind][0]:
        raise LayoutError(f"{what}: {kind}(...) reads {KINDS[kind][0]} source dimensions, got {len(source)} in "
                          f"'{part}'")
    return [Item(kind, tuple(source))]


@dataclass(frozen=True)
class VectorLayout:
    """A source vector of ``source_dim`` mapped into a model vector of ``model_dim`` (module docstring)."""

    spec: str | None
    items: tuple[Item, ...]
    source_dim: int
    model_dim: int
    names: tuple[str, ...] | None = None
    reference_dim: int | None = None
    reference_names: tuple[str, ...] | None = None

    @classmethod
    def parse(cls, spec: str | None, source_dim: int, model_dim: int, names: Sequence[str] | None = None,
              what: str = "layout", reference_dim: int | None = None,
              reference_names: Sequence[str] | None = None) -> VectorLayout:
        """``spec`` for a source of ``source_dim`` (with per-dimension ``names``, if declared); LayoutError naming
        ``what`` and the options when it does not parse or fit. An action layout passes its state source's width
        (``reference_dim``) and names, which ``delta`` items read."""
        names = tuple(names) if names is not None else None
        reference_names = tuple(reference_names) if reference_names is not None else None
        reference = None if reference_dim is None else (reference_dim, reference_names)
        if spec is None or not spec.strip():
            if source_dim > model_dim:
                listed = f" ({', '.join(names)})" if names else ""
                raise LayoutError(f"{what}: the source has {source_dim} dimensions{listed}, more than the model's "
                                  f"{model_dim}: choose the ones to keep (names, indices or A:B slices, with euler/"
                                  "quat/gripper conversions), or a model config with more")
            items = tuple(Item("dim", (i,)) for i in range(source_dim))
        else:
            items = tuple(i for part in _split(spec) for i in _item(part, names, source_dim, what, reference))
            read = [s for item in items for s in item.source]
            if len(read) != len(set(read)):
                twice = sorted({s for s in read if read.count(s) > 1})
                raise LayoutError(f"{what}: layout '{spec}' reads source dimension(s) {twice} twice (the policy's "
                                  "answer in the robot's layout would be ambiguous)")
        width = sum(i.width for i in items)
        if width > model_dim:
            raise LayoutError(f"{what}: layout '{spec}' fills {width} model dimensions, more than the model's "
                              f"{model_dim}")
        return cls(spec.strip() if spec else None, items, source_dim, model_dim, names, reference_dim,
                   reference_names)

    @property
    def valid(self) -> list[bool]:
        """Per model dimension: whether an item fills it (False: padding)."""
        width = sum(i.width for i in self.items)
        return [True] * width + [False] * (self.model_dim - width)

    def apply(self, x: np.ndarray) -> np.ndarray:
        """Source vectors ``[..., source_dim]`` -> model vectors ``[..., model_dim]`` float32 (padding 0)."""
        x = np.asarray(x, dtype=np.float64)
        if x.shape[-1] != self.source_dim:
            raise LayoutError(f"a vector of {x.shape[-1]} dimensions for a layout of a {self.source_dim}-dimensional "
                              "source")
        out = np.zeros((*x.shape[:-1], self.model_dim))
        at = 0
        for item in self.items:
            values = x[..., list(item.source)]
            out[..., at:at + item.width] = _convert(item, values)
            at += item.width
        return out.astype(np.float32)

    @property
    def deltas(self) -> list[tuple[int, int]]:
        """(model dimension, state source dimension) of every ``delta`` item."""
        pairs, at = [], 0
        for item in self.items:
            if item.kind == "delta":
                pairs.append((at, item.args[0]))
            at += item.width
        return pairs

    def reference(self, state: np.ndarray) -> np.ndarray:
        """What the model's action is relative to, for source states ``[..., reference_dim]``: ``[..., model_dim]``
        float32, the state's values in the ``delta`` dimensions and 0 elsewhere."""
        state = np.asarray(state, dtype=np.float64)
        if self.reference_dim is not None and state.shape[-1] != self.reference_dim:
            raise LayoutError(f"a state of {state.shape[-1]} dimensions for an action layout relative to a "
                              f"{self.reference_dim}-dimensional state")
        out = np.zeros((*state.shape[:-1], self.model_dim))
        for model, source in self.deltas:
            out[..., model] = state[..., source]
        return out.astype(np.float32)

    def invert(self, y: np.ndarray, state: np.ndarray | None = None) -> np.ndarray:
        """Model vectors ``[..., model_dim]`` -> the source's own layout ``[..., source_dim]`` float32 (dimensions no
        item reads: 0). A layout with ``delta`` items needs the source ``state`` they are relative to (the robot's
        current state, ``[reference_dim]`` or broadcastable)."""
        y = np.asarray(y, dtype=np.float64)
        if self.deltas:
            if state is None:
                raise LayoutError(f"action layout '{self.spec}' is relative to the state (delta): its inverse needs "
                                  "the robot's current state")
            y = y + self.reference(state)
        out = np.zeros((*y.shape[:-1], self.source_dim))
        at = 0
        for item in self.items:
            out[..., list(item.source)] = _unconvert(item, y[..., at:at + item.width])
            at += item.width
        return out.astype(np.float32)

    def describe(self) -> list[str]:
        """One line per item: model dimensions <- source dimensions (by name where declared), the conversion."""
        lines, at = [], 0
        for item in self.items:
            source = ", ".join(self.names[i] if self.names else str(i) for i in item.source)
            dims = f"{at}" if item.width == 1 else f"{at}-{at + item.width - 1}"
            how = {"dim": "", "euler": " (quaternion x,y,z,w -> Euler xyz)",
                   "quat": " (Euler xyz -> quaternion x,y,z,w)"}.get(item.kind, "")
            if item.kind == "gripper":
                how = f" (gripper: {item.args[0]:g} closed -> 0, {item.args[1]:g} open -> 1)"
            if item.kind == "delta":
                state = self.reference_names[item.args[0]] if self.reference_names else f"state {item.args[0]}"
                how = f" minus {state} at the clip's current frame (delta)"
            lines.append(f"model {dims} <- {source}{how}")
            at += item.width
        if at < self.model_dim:
            lines.append(f"model {at}-{self.model_dim - 1}: padding (no loss on actions, zero state)"
                         if at < self.model_dim - 1 else f"model {at}: padding (no loss on actions, zero state)")
        return lines

    def to_json(self) -> dict:
        entry = {"spec": self.spec, "source_dim": self.source_dim, "model_dim": self.model_dim,
                 "names": list(self.names) if self.names else None}
        if self.deltas:
            entry["reference_dim"] = self.reference_dim
            entry["reference_names"] = list(self.reference_names) if self.reference_names else None
        return entry

    @classmethod
    def from_json(cls, entry: dict) -> VectorLayout:
        return cls.parse(entry.get("spec"), int(entry["source_dim"]), int(entry["model_dim"]), entry.get("names"),
                         reference_dim=entry.get("reference_dim"), reference_names=entry.get("reference_names"))


def _convert(item: Item, values: np.ndarray) -> np.ndarray:
    if item.kind in ("dim", "delta"):  # a delta's state is subtracted per clip (data/clips.py), not per frame
        return values
    if item.kind == "gripper":
        closed, opened = item.args
        return (values - closed) / (opened - closed)
    from scipy.spatial.transform import Rotation

    flat = values.reshape(-1, values.shape[-1])
    if item.kind == "euler":
        converted = Rotation.from_quat(flat).as_euler(EULER)
    else:
        converted = _canonical(Rotation.from_euler(EULER, flat).as_quat())
    return converted.reshape(*values.shape[:-1], item.width)


def _unconvert(item: Item, values: np.ndarray) -> np.ndarray:
    if item.kind in ("dim", "delta"):
        return values
    if item.kind == "gripper":
        closed, opened = item.args
        return values * (opened - closed) + closed
    from scipy.spatial.transform import Rotation

    flat = values.reshape(-1, values.shape[-1])
    if item.kind == "euler":
        converted = _canonical(Rotation.from_euler(EULER, flat).as_quat())
    else:
        converted = Rotation.from_quat(flat).as_euler(EULER)
    return converted.reshape(*values.shape[:-1], len(item.source))


def _canonical(quat: np.ndarray) -> np.ndarray:
    """Quaternions (x, y, z, w) with w >= 0: q and -q are one rotation."""
    return np.where(quat[..., 3:] < 0, -quat, quat)


@dataclass(frozen=True)
class RobotLayout:
    """A robot source's state and action layouts (what travels in meta.json, stats.json and bundles)."""

    state: VectorLayout
    action: VectorLayout

    def to_json(self) -> dict:
        return {"state": self.state.to_json(), "action": self.action.to_json()}

    @classmethod
    def from_json(cls, entry: dict) -> RobotLayout:
        return cls(VectorLayout.from_json(entry["state"]), VectorLayout.from_json(entry["action"]))
