import os
import sys

sys.path.insert(0, os.path.dirname(__file__))

import pytest  # noqa: E402

from tinyscene import write_tiny_scene  # noqa: E402


@pytest.fixture(scope="session")
def tiny_scene(tmp_path_factory) -> str:
    """The tiny test scene (tests/tinyscene.py: an 80-tet ball on a plane), written once per
    session; tests read it and never change it (a variant: ``write_tiny_scene(tmp_path, ...)``)."""
    return write_tiny_scene(tmp_path_factory.mktemp("tiny"))
