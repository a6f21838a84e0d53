"""The library API named in datagraph_cli/__init__.py: every name imports, and the README's example runs."""

from __future__ import annotations

import subprocess
import sys

import pytest

import datagraph_cli


def test_every_public_name_imports():
    names = [n for n in datagraph_cli.__all__ if n != "__version__"]
    assert sorted(names) == sorted(datagraph_cli._EXPORTS)
    for name in names:
        assert getattr(datagraph_cli, name).__name__ == name


def test_an_unknown_name_is_an_attribute_error():
    with pytest.raises(AttributeError, match="has no attribute 'nope'"):
        datagraph_cli.nope  # noqa: B018


def test_importing_the_package_loads_neither_half():
    code = (
        "import sys, datagraph_cli; print(sorted(m for m in sys.modules if m.startswith(('datagraph_cli.', 'numpy'))))"
    )
    out = subprocess.run([sys.executable, "-c", code], capture_output=True, text=True, check=True).stdout
    assert out.strip() == "[]"


@pytest.mark.slow
def test_the_docstring_example_asks_the_sample_store(sample_store_copy):
    from datagraph_cli import Asking, load_store, make_backend, open_cache, query_near

    store = load_store(sample_store_copy)
    asking = Asking(backend=make_backend("builtin"), cache=open_cache(store))
    run, plan = query_near(store, "is there a person lying on the floor?", asking, node=0)
    found = [r.node for r in run if r.found]
    assert found == [3, 4, 6, 7]  # every node that measures the person (README: the sample's answers)
