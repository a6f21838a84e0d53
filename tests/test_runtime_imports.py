"""The package runs on its runtime dependencies alone: no module imports what only the test extra
installs (open3d, pytest, hypothesis) or an optional extra (rerun: `datagraph[rerun]`, also in the
test extra). A user's `scripts/setup.sh` (no --test) has none of them: an import of one in the build
half broke `datagraph build` for every user while the suite passed."""

import subprocess
import sys

TEST_ONLY = ("open3d", "pytest", "hypothesis", "rerun")

BLOCK_AND_IMPORT = f"""
import importlib, importlib.abc, pkgutil, sys

class Block(importlib.abc.MetaPathFinder):
    def find_spec(self, name, path=None, target=None):
        if name.split(".")[0] in {TEST_ONLY!r}:
            raise ModuleNotFoundError(f"No module named {{name!r}} (test extra only)")
        return None

sys.meta_path.insert(0, Block())
for m in list(sys.modules):
    if m.split(".")[0] in {TEST_ONLY!r}:
        del sys.modules[m]
import datagraph_cli
for info in pkgutil.walk_packages(datagraph_cli.__path__, "datagraph_cli."):
    if not info.name.endswith("__main__"):  # it runs the CLI
        importlib.import_module(info.name)
print("ok")
"""


def test_every_module_imports_without_the_test_extra():
    proc = subprocess.run([sys.executable, "-c", BLOCK_AND_IMPORT], capture_output=True, text=True, timeout=300)
    assert proc.returncode == 0 and proc.stdout.strip() == "ok", proc.stderr[-2000:]
