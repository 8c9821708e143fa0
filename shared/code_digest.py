"""What a cache keyed by code hashes: the code's syntax, not its text.

A cached fly-through or benchmark recording is stale when the code that made it changes what it
does. Comments, docstrings and line numbers change nothing it does, and hashing them made every
documentation edit re-plan the demo's fly-through (a slower first start) and re-record bench
navigation's procedures (about 25 minutes).
"""

from __future__ import annotations

import ast
import hashlib
from pathlib import Path

_DOCUMENTED = (ast.Module, ast.ClassDef, ast.FunctionDef, ast.AsyncFunctionDef)


def code_digest(path: str | Path) -> bytes:
    """SHA-256 of the Python file's syntax tree without docstrings (comments never reach the tree)
    and without line and column numbers."""
    tree = ast.parse(Path(path).read_bytes(), filename=str(path))
    for node in ast.walk(tree):
        if isinstance(node, _DOCUMENTED) and node.body and _is_docstring(node.body[0]):
            node.body = node.body[1:] or [ast.Pass()]
    return hashlib.sha256(ast.dump(tree, include_attributes=False).encode()).digest()


def _is_docstring(statement: ast.stmt) -> bool:
    return (
        isinstance(statement, ast.Expr)
        and isinstance(statement.value, ast.Constant)
        and isinstance(statement.value.value, str)
    )
