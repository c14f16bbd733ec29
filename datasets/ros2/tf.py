"""Static transforms from ``/tf_static`` and chained look-ups in them."""

from __future__ import annotations

from collections import deque
from collections.abc import Mapping

import numpy as np

from .decode import _T, _finite, _norm_frame, _quat_problem, _Topic, _xyz, _xyzw


def _read_tf_static(topic: _Topic) -> dict[str, list[tuple[str, np.ndarray]]]:
    """Undirected edges of the static transform tree: frame -> [(neighbour, T_frame_neighbour)]."""
    edges: dict[str, list[tuple[str, np.ndarray]]] = {}
    for k in range(len(topic.raws)):
        m = topic.decode(k)
        try:
            items = list(m.transforms)
        except AttributeError as exc:
            raise topic.error(f"not a tf2_msgs/msg/TFMessage ({exc})", k) from exc
        for j, tr in enumerate(items):
            parent, child = _norm_frame(tr.header.frame_id), _norm_frame(tr.child_frame_id)
            p, q = _xyz(tr.transform.translation), _xyzw(tr.transform.rotation)
            if not _finite(p + q) or _quat_problem(q) is not None:
                raise topic.error("not a finite rigid transform", k, None, f"transforms[{j}]")
            T_parent_child = _T(p, q)
            edges.setdefault(parent, []).append((child, T_parent_child))
            edges.setdefault(child, []).append((parent, _inverse(T_parent_child)))
    return edges


def _inverse(T: np.ndarray) -> np.ndarray:
    out = np.eye(4)
    out[:3, :3] = T[:3, :3].T
    out[:3, 3] = -T[:3, :3].T @ T[:3, 3]
    return out


def _tf_lookup(
    edges: Mapping[str, list[tuple[str, np.ndarray]]], body: str, sensor: str
) -> np.ndarray | None:
    """``T_body_sensor`` through the static tree (breadth-first), or None when unconnected."""
    if body not in edges:
        return None
    seen = {body: np.eye(4)}
    queue = deque([body])
    while queue:
        f = queue.popleft()
        for nb, T_f_nb in edges[f]:
            if nb not in seen:
                seen[nb] = seen[f] @ T_f_nb
                if nb == sensor:
                    return seen[nb]
                queue.append(nb)
    return None
