"""docs/parameters.md's prose list of what changes at run time and what is refused names every
parameter of the table, each on the side the table puts it (runtime_changeable)."""

from __future__ import annotations

import pathlib
import re

from stereonet_ros.pipeline.parameters import PARAMETERS

DOC = pathlib.Path(__file__).resolve().parents[2] / "docs" / "parameters.md"


def _lists() -> tuple[set[str], set[str]]:
    """The parameters the paragraph names as changing at run time, and those it names as refused."""
    text = DOC.read_text().split("<!-- /parameter table -->", 1)[1]
    changing = re.search(r"At run time \(`ros2 param set`.*?these change:(.*?)\n\s*Every other parameter", text, re.S)
    refused = re.search(r"Every other parameter is \*\*refused\*\*(.*?)A model change", text, re.S)
    assert changing and refused, "docs/parameters.md: the run-time paragraph is not where this test reads it"
    names = {spec.name for spec in PARAMETERS}

    def named(part: str) -> set[str]:
        return set(re.findall(r"`([a-z_]+)`", part)) & names
    return named(changing.group(1)), named(refused.group(1))


def test_the_docs_list_every_parameter_on_its_side():
    changing, refused = _lists()
    assert changing == {spec.name for spec in PARAMETERS if spec.runtime_changeable}
    assert refused - {"adapt"} == {spec.name for spec in PARAMETERS if not spec.runtime_changeable}
