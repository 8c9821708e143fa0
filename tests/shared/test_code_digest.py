from shared.code_digest import code_digest

CODE = '''"""A module."""

import math


def area(r):
    """The disc's area."""
    return math.pi * r * r  # pi r squared


class Disc:
    """A disc."""

    def __init__(self, r):
        self.r = r
'''


def _digest(tmp_path, text: str) -> bytes:
    path = tmp_path / "m.py"
    path.write_text(text)
    return code_digest(path)


def test_docstrings_comments_and_blank_lines_do_not_change_the_digest(tmp_path):
    base = _digest(tmp_path, CODE)
    edited = CODE.replace('"""The disc\'s area."""', '"""Pi r squared, in mm^2."""')
    edited = edited.replace("# pi r squared", "# the formula").replace("\n\n\nclass", "\n\n\n\nclass")
    assert _digest(tmp_path, edited) == base
    # A docstring that was the whole body leaves an empty body; that is still the same code.
    assert _digest(tmp_path, CODE.replace('    """A disc."""\n', "")) == base


def test_a_change_to_what_the_code_does_changes_the_digest(tmp_path):
    base = _digest(tmp_path, CODE)
    assert _digest(tmp_path, CODE.replace("r * r", "r**2")) != base
    assert _digest(tmp_path, CODE.replace("self.r = r", "self.r = 2 * r")) != base
    assert _digest(tmp_path, CODE.replace("return math.pi", 'print("x")\n    return math.pi')) != base
