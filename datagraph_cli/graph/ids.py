"""Node ids: checking one a caller gave, and writing a list of them compactly in messages."""

from __future__ import annotations

import numbers
import operator
from collections.abc import Collection, Iterable

from datagraph_cli.errors import InputError


def format_ids(ids: Iterable[int], max_groups: int = 12) -> str:
    """Compact range list of ids: ``[0,1,2,3,5,7,8]`` -> ``"0-3, 5, 7-8"`` (long lists are cut)."""
    values = sorted(set(ids))
    groups: list[str] = []
    i = 0
    while i < len(values):
        j = i
        while j + 1 < len(values) and values[j + 1] == values[j] + 1:
            j += 1
        groups.append(str(values[i]) if i == j else f"{values[i]}-{values[j]}")
        i = j + 1
    if not groups:
        return "none"
    if len(groups) > max_groups:
        return ", ".join(groups[:max_groups]) + f", ... ({len(groups) - max_groups} more ranges)"
    return ", ".join(groups)


def _nearest_ids(ids: Collection[int], node: int, n: int = 3) -> list[int]:
    return sorted(ids, key=lambda v: (abs(v - node), v))[:n]


def _as_id(node: object) -> int | None:
    """``node`` as an int id (ints, numpy integers, integral floats, digit strings), None if it is none."""
    if isinstance(node, str):
        try:
            return int(node.strip())
        except ValueError:
            return None
    if isinstance(node, bool):
        return None
    if isinstance(node, numbers.Integral):
        return operator.index(node)
    if isinstance(node, numbers.Real) and float(node).is_integer():
        return int(float(node))
    return None


def check_node(ids: Collection[int], node: object, *, param: str = "node") -> int:
    """Return ``node`` as one of ``ids`` (a graph, a store's ``nodes``), or raise InputError naming the
    ids that exist.

    ``param``: the parameter the id came from (``node``, ``source``, ``target``, ``path``)."""
    nid = _as_id(node)
    if nid is None:
        raise InputError(f"node id {node!r} is not an integer; give a node id such as 0", param=param)
    if len(ids) == 0:
        raise InputError(
            f"node {nid} does not exist: the graph has no nodes; rebuild the store from a log with more data",
            param=param,
        )
    if nid not in ids:
        near = ", ".join(map(str, _nearest_ids(ids, nid)))
        raise InputError(
            f"node {nid} does not exist; the graph has {len(ids)} nodes "
            f"with ids {format_ids(ids)} (nearest ids: {near})",
            param=param,
        )
    return nid
