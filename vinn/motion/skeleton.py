"""The joint hierarchy and forward kinematics."""
from __future__ import annotations

import re
from dataclasses import dataclass, field

import torch

from .rotations import quat_mul, quat_rotate

Tensor = torch.Tensor

_PREFIX = re.compile(r"^(def|org|mch|bip\d*|mixamorig\d*)[-_ .:]", re.I)


@dataclass(frozen=True)
class Skeleton:
    """Joints in depth-first order: a parent always comes before its children."""

    names: tuple[str, ...]
    parents: tuple[int, ...]  # -1 for the root
    offsets: tuple[tuple[float, float, float], ...]  # rest translation from the parent
    end_sites: dict[int, tuple[float, float, float]] = field(default_factory=dict)

    def __len__(self) -> int:
        return len(self.names)

    def index(self, name: str) -> int:
        try:
            return self.names.index(name)
        except ValueError:
            raise KeyError(f"skeleton has no joint {name!r}; joints: {', '.join(self.names)}") from None

    def offsets_tensor(self, dtype: torch.dtype = torch.float64) -> Tensor:
        return torch.tensor(self.offsets, dtype=dtype)

    def mirror_pairs(self, left: str = "_L", right: str = "_R") -> list[int]:
        """For each joint, the index of its left/right counterpart (itself if central)."""
        out = []
        for n in self.names:
            other = n[: -len(left)] + right if n.endswith(left) else (
                n[: -len(right)] + left if n.endswith(right) else n)
            out.append(self.names.index(other) if other in self.names else self.names.index(n))
        return out

    def children(self, j: int) -> list[int]:
        return [c for c, p in enumerate(self.parents) if p == j]

    def with_end_sites(self, units_per_metre: float) -> "Skeleton":
        """Every leaf's End Site of a real length, straight on from its bone (half the bone,
        5 to 15 cm): importers make a leaf's bone from it (Blender warns at zero length)."""
        ends = dict(self.end_sites)
        for j in range(len(self)):
            if self.children(j) or any(abs(v) > 1e-9 for v in ends.get(j, (0.0, 0.0, 0.0))):
                continue
            o = torch.tensor(self.offsets[j], dtype=torch.float64)
            n = float(o.norm())
            length = min(max(0.5 * n, 0.05 * units_per_metre), 0.15 * units_per_metre)
            d = o / n if n > 1e-9 else torch.tensor([0.0, 1.0, 0.0], dtype=torch.float64)
            ends[j] = tuple(float(v) for v in d * length)
        return Skeleton(self.names, self.parents, self.offsets, ends)

    def to_dict(self) -> dict:
        return {"names": list(self.names), "parents": list(self.parents),
                "offsets": [list(o) for o in self.offsets],
                "end_sites": {str(k): list(v) for k, v in self.end_sites.items()}}

    @classmethod
    def from_dict(cls, d: dict) -> "Skeleton":
        return cls(tuple(d["names"]), tuple(d["parents"]),
                   tuple(tuple(o) for o in d["offsets"]),
                   {int(k): tuple(v) for k, v in d.get("end_sites", {}).items()})


def unique_name(name: str, taken: set[str]) -> str:
    """`name`, or name_2, name_3, ... where it is taken; the one returned is taken then (a
    file format's joint names, made safe, may clash)."""
    out, k = name, 2
    while out in taken:
        out, k = f"{name}_{k}", k + 1
    taken.add(out)
    return out


def forward_kinematics(parents: tuple[int, ...], local_rot: Tensor,
                       local_pos: Tensor) -> tuple[Tensor, Tensor]:
    """Global quaternions and positions from local ones, shape (..., J, 4) and (..., J, 3)."""
    grot, gpos = [local_rot[..., 0, :]], [local_pos[..., 0, :]]
    for j in range(1, len(parents)):
        p = parents[j]
        gpos.append(quat_rotate(grot[p], local_pos[..., j, :]) + gpos[p])
        grot.append(quat_mul(grot[p], local_rot[..., j, :]))
    return torch.stack(grot, -2), torch.stack(gpos, -2)


def side_and_base(name: str) -> tuple[str, str]:
    """('L' | 'R' | '', the name without namespace, side and separators, lower case)."""
    n = name.rsplit(":", 1)[-1].rsplit("|", 1)[-1]
    n = _PREFIX.sub("", n)
    side = ""
    for pat, s in ((r"^(left)(?=[A-Z_\-. ]|$)", "L"), (r"^(right)(?=[A-Z_\-. ]|$)", "R"),
                   (r"^[Ll](?=[A-Z])", "L"), (r"^[Rr](?=[A-Z])", "R"),
                   (r"^[Ll][_\-. ]", "L"), (r"^[Rr][_\-. ]", "R"),
                   (r"[_\-. ][Ll]$", "L"), (r"[_\-. ][Rr]$", "R"), (r"[_\-. ][Ll](?=[_\-. ]\d+$)", "L"),
                   (r"[_\-. ][Rr](?=[_\-. ]\d+$)", "R"), (r"(?i)left", "L"), (r"(?i)right", "R")):
        m = re.search(pat, n)
        if m:
            side, n = s, n[:m.start()] + n[m.end():]
            break
    return side, re.sub(r"[_\-. ]", "", n).lower()
