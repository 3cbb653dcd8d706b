"""A tf tree read from a log: static and time-stamped links, composed and interpolated like tf2.

Each link is `T_parent_child` (the child frame's pose in its parent). A chain between two frames
goes through their closest common ancestor; every dynamic link on it is interpolated at the
query time (linear position, slerp rotation) between the two samples around it. A time outside
a link's samples (no extrapolation, as in tf2) or frames that do not connect give no pose.
"""

from __future__ import annotations

from collections import defaultdict
from collections.abc import Sequence
from dataclasses import dataclass, field

import numpy as np
from numpy.typing import NDArray

from epg.errors import DatasetError
from epg.geometry.poses import QUATERNION_TOLERANCE, quaternions_off_unit, tum_to_matrix


class TfError(DatasetError):
    """Two frames of a tf tree never connect, a frame has two parents, the links form a cycle,
    or a link's rotation is not one."""


def check_rotations(parent: str, child: str, quats: NDArray[np.float64],
                    times: NDArray[np.float64] | None = None) -> None:
    """Refuse a link whose quaternions are far from unit norm (the readers' one rule,
    `quaternions_off_unit`): a scaled quaternion is not a rotation, so it is not normalised."""
    q = np.asarray(quats, dtype=np.float64).reshape(-1, 4)
    bad = np.flatnonzero(quaternions_off_unit(q))
    if bad.size:
        i = int(bad[0])
        at = f" at {times[i]:.3f} s" if times is not None else " (static)"
        raise TfError(f"tf {parent} -> {child}{at} has a quaternion of norm {np.linalg.norm(q[i]):.4g}, "
                      f"not 1 (tolerance {QUATERNION_TOLERANCE}; {bad.size} such samples)")


@dataclass
class SampledPoses:
    """Time-stamped poses (one tf link, or a pose topic), interpolated at query times."""

    times: NDArray[np.float64]
    """[M] seconds, strictly increasing."""
    translations: NDArray[np.float64]
    quats: NDArray[np.float64]
    """[M, 4] x, y, z, w."""

    @classmethod
    def from_samples(cls, times: list[float] | NDArray[np.float64],
                     translations: list[list[float]] | NDArray[np.float64],
                     quats: list[list[float]] | NDArray[np.float64]) -> SampledPoses:
        """Samples sorted by time; for equal times the last one wins; zero quaternions dropped."""
        t = np.asarray(times, dtype=np.float64).reshape(-1)
        p = np.asarray(translations, dtype=np.float64).reshape(-1, 3)
        q = np.asarray(quats, dtype=np.float64).reshape(-1, 4)
        good = np.isfinite(t) & np.isfinite(p).all(axis=1) & np.isfinite(q).all(axis=1)
        good &= np.linalg.norm(q, axis=1) > 1e-9
        t, p, q = t[good], p[good], q[good]
        order = np.argsort(t, kind="stable")
        t, p, q = t[order], p[order], q[order]
        last = np.append(t[1:] != t[:-1], True) if len(t) else np.zeros(0, bool)
        return cls(t[last], p[last], q[last] / np.linalg.norm(q[last], axis=1, keepdims=True))

    def __len__(self) -> int:
        return int(self.times.shape[0])

    def at(self, query: NDArray[np.float64]) -> tuple[NDArray[np.float64], NDArray[np.bool_]]:
        """[N, 4, 4] poses at `query` times and where they exist (inside the sampled span)."""
        query = np.asarray(query, dtype=np.float64).reshape(-1)
        T = np.tile(np.eye(4), (len(query), 1, 1))
        if len(self) == 0:
            return T, np.zeros(len(query), bool)
        if len(self) == 1:
            ok = query == self.times[0]
            T[:] = tum_to_matrix(np.concatenate([self.translations[0], self.quats[0]]))
            return T, ok
        ok = (query >= self.times[0]) & (query <= self.times[-1])
        t = np.clip(query, self.times[0], self.times[-1])
        from scipy.spatial.transform import Rotation, Slerp

        T[:, :3, :3] = Slerp(self.times, Rotation.from_quat(self.quats))(t).as_matrix()
        for axis in range(3):
            T[:, axis, 3] = np.interp(t, self.times, self.translations[:, axis])
        return T, ok

    def span(self) -> str:
        return f"{self.times[0]:.3f} to {self.times[-1]:.3f} s" if len(self) else "no samples"


@dataclass
class TfTree:
    """Links of a tf tree: `parent[child]`, with either a static transform or sampled poses."""

    parent: dict[str, str] = field(default_factory=dict)
    static: dict[str, NDArray[np.float64]] = field(default_factory=dict)
    dynamic: dict[str, SampledPoses] = field(default_factory=dict)
    counts: dict[str, int] = field(default_factory=dict)
    """Messages per child frame (how often each link was published)."""

    @classmethod
    def from_transforms(cls, static: Sequence[tuple[str, str, list[float]]],
                        dynamic: Sequence[tuple[float, str, str, list[float]]],
                        blocks: Sequence[tuple[str, str, NDArray[np.float64], NDArray[np.float64]]] = (),
                        ) -> TfTree:
        """A tree from `(parent, child, [tx ty tz qx qy qz qw])` static links, `(stamp, parent,
        child, [...])` dynamic samples and `(parent, child, stamps [n], values [n, 7])` blocks
        of samples. A frame published both ways keeps its samples."""
        tree = cls()
        parts: dict[str, list[tuple[NDArray[np.float64], NDArray[np.float64]]]] = defaultdict(list)
        single: dict[str, list[tuple[float, list[float]]]] = defaultdict(list)
        linked: set[tuple[str, str]] = set()
        for stamp, parent, child, values in dynamic:
            if (parent, child) not in linked:
                tree._link(parent, child)
                linked.add((parent, child))
            single[child].append((stamp, values))
        for parent, child, stamps, table in blocks:
            tree._link(parent, child)
            parts[child].append((np.asarray(stamps, np.float64), np.asarray(table, np.float64)))
        for child, rows in single.items():
            parts[child].append((np.asarray([t for t, _ in rows], np.float64),
                                 np.asarray([v for _, v in rows], np.float64).reshape(-1, 7)))
        for parent, child, values in static:
            tree._link(parent, child)
            if child not in parts:
                check_rotations(parent, child, np.asarray(values, np.float64)[3:7])
                tree.static[child] = tum_to_matrix(values)
                tree.counts[child] = tree.counts.get(child, 0) + 1
        for child, chunks in parts.items():
            times = np.concatenate([t for t, _ in chunks])
            table = np.concatenate([v for _, v in chunks])
            check_rotations(tree.parent[child], child, table[:, 3:], times)
            tree.dynamic[child] = SampledPoses.from_samples(times, table[:, :3], table[:, 3:])
            tree.counts[child] = len(times)
        tree.check_acyclic()
        return tree

    def check_acyclic(self) -> None:
        """Refuse links that form a cycle (a -> b -> a, or a frame its own parent), naming it:
        a tf tree has none, and a chain through one has no root to compose from."""
        done: set[str] = set()
        for start in sorted(self.parent):
            path: list[str] = []
            on_path: set[str] = set()
            node = start
            while node in self.parent and node not in done:
                if node in on_path:
                    loop = path[path.index(node):][::-1]
                    first = loop.index(min(loop))
                    cycle = [*loop[first:], *loop[:first], loop[first]]
                    raise TfError(f"tf links form a cycle: {' -> '.join(cycle)}; a tf tree has "
                                  "none (each frame has one parent, up to a root)")
                on_path.add(node)
                path.append(node)
                node = self.parent[node]
            done.update(path)

    def _link(self, parent: str, child: str) -> None:
        have = self.parent.setdefault(child, parent)
        if have != parent:
            raise TfError(f"tf frame '{child}' has two parents, '{have}' and '{parent}'")

    @property
    def frames(self) -> list[str]:
        return sorted(set(self.parent) | set(self.parent.values()))

    def ancestors(self, frame: str) -> list[str]:
        """`frame`, its parent, ... up to its root."""
        chain = [frame]
        while chain[-1] in self.parent and len(chain) <= len(self.parent):
            chain.append(self.parent[chain[-1]])
        return chain

    def root(self, frame: str) -> str:
        return self.ancestors(frame)[-1]

    def children(self) -> dict[str, list[str]]:
        kids: dict[str, list[str]] = defaultdict(list)
        for child, parent in sorted(self.parent.items()):
            kids[parent].append(child)
        return kids

    def roots(self) -> list[str]:
        return sorted(f for f in self.frames if f not in self.parent)

    def connects(self, target: str, source: str) -> bool:
        return target == source or self.root(target) == self.root(source)

    def _down(self, ancestor: str, frame: str, times: NDArray[np.float64],
              ) -> tuple[NDArray[np.float64], NDArray[np.bool_], list[str]]:
        """T_ancestor_frame at `times`, where every link exists, and why not per time."""
        n = len(times)
        T = np.tile(np.eye(4), (n, 1, 1))
        ok = np.ones(n, bool)
        why = [""] * n
        node = frame
        while node != ancestor:
            parent = self.parent[node]
            if node in self.static:
                T = self.static[node] @ T
            else:
                link = self.dynamic[node]
                T_link, have = link.at(times)
                T = T_link @ T
                for i in np.flatnonzero(ok & ~have):
                    why[i] = (f"no tf {parent} -> {node} at {times[i]:.3f} s "
                              f"(published {link.span()})")
                ok &= have
            node = parent
        return T, ok, why

    def lookup(self, target: str, source: str, times: NDArray[np.float64],
               ) -> tuple[NDArray[np.float64], NDArray[np.bool_], list[str]]:
        """T_target_source ([N, 4, 4]: the source frame's pose in the target frame) at `times`,
        a mask of the times where the whole chain has data, and the reason where it has not."""
        times = np.asarray(times, dtype=np.float64).reshape(-1)
        for frame in (target, source):
            if frame not in self.parent and frame not in self.parent.values():
                known = ", ".join(self.frames) or "none"
                raise TfError(f"tf frame '{frame}' is not in the tf tree (frames: {known})")
        if not self.connects(target, source):
            raise TfError(f"tf frames '{target}' and '{source}' never connect (their trees have "
                          f"roots '{self.root(target)}' and '{self.root(source)}')")
        up_target = self.ancestors(target)
        common = next(f for f in self.ancestors(source) if f in up_target)
        T_c_s, ok_s, why_s = self._down(common, source, times)
        T_c_t, ok_t, why_t = self._down(common, target, times)
        why = [a or b for a, b in zip(why_s, why_t)]
        return np.linalg.inv(T_c_t) @ T_c_s, ok_s & ok_t, why
