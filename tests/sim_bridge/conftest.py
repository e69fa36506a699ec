"""Make ``import sim_bridge`` find the package, not this test folder.

pytest's default (prepend) import mode puts ``tests/`` on sys.path, where the folder
``tests/sim_bridge`` (no ``__init__.py``) is a namespace package named ``sim_bridge`` that
shadows the editable install (its finder runs after the path finder). Putting the
repository root first lets the real, regular package win. (Project-wide fix: pytest's
``pythonpath = ["."]`` in pyproject.toml.)
"""

import sys
from pathlib import Path

_ROOT = str(Path(__file__).resolve().parents[2])
if _ROOT not in sys.path:
    sys.path.insert(0, _ROOT)
for _name in [n for n in sys.modules if n == "sim_bridge" or n.startswith("sim_bridge.")]:
    if getattr(sys.modules[_name], "__file__", None) is None:
        del sys.modules[_name]  # a namespace stand-in imported before this ran
