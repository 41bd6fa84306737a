import pathlib

import pytest

from stereonet_ros.pipeline.parameters import (
    PARAMETERS,
    TABLE_MARKERS,
    load_params_file,
    markdown_table,
    read_params_file,
)

REPO = pathlib.Path(__file__).resolve().parents[2]


def test_shipped_yaml_is_valid_and_complete():
    """Every parameter is written out in the shipped YAML (read without defaults filled in, so a
    parameter missing from the file fails here), with the values the node declares by default."""
    written = read_params_file(REPO / "config" / "stereonet.yaml")
    assert set(written) == {spec.name for spec in PARAMETERS}
    assert written == {spec.name: spec.default for spec in PARAMETERS}
    assert load_params_file(REPO / "config" / "stereonet.yaml") == written


def write(tmp_path, body):
    path = tmp_path / "p.yaml"
    path.write_text(body)
    return path


def test_node_section_and_wildcard_are_read(tmp_path):
    path = write(tmp_path, "/**:\n  ros__parameters:\n    k: 4\n    refinement_levels: 1\n"
                           "/cam/stereonet_node:\n  ros__parameters:\n    precision: bf16\n    slop: 1\n"
                           "other_node:\n  ros__parameters:\n    k: 3\n")
    values = load_params_file(path)
    assert (values["k"], values["refinement_levels"], values["precision"], values["slop"]) == (4, 1, "bf16", 1.0)


@pytest.mark.parametrize("body,message", [
    ("k: 5", "'k' = 5 is invalid: expected an integer in \\[3, 4\\]"),
    ("input_scale: 2", "'input_scale' = 2.0 is invalid: expected a number in \\[0.25, 1.0\\]"),
    ("precision: fp64", "one of: auto, fp32, fp16, bf16"),
    ("device: gpu", "auto, cpu, cuda or cuda:N"),
    ("k: three", "'k' = 'three' is invalid: expected an integer"),
    ("kay: 3", "unknown parameter 'kay'"),
    ("refinement_levels: 4", "exceeds k=3"),
])
def test_invalid_values_name_the_problem(tmp_path, body, message):
    with pytest.raises(ValueError, match=message):
        load_params_file(write(tmp_path, f"/**:\n  ros__parameters:\n    {body}\n"))


def test_unreadable_file(tmp_path):
    with pytest.raises(ValueError, match="cannot read parameter file"):
        load_params_file(tmp_path / "absent.yaml")


def test_docs_parameter_table_is_the_one_rendered_from_the_definitions():
    """docs/parameters.md shows exactly the table rendered from PARAMETERS (every parameter, its
    real default, run-time change and meaning, nothing else), so the two cannot drift apart."""
    text = (REPO / "docs" / "parameters.md").read_text()
    start, end = TABLE_MARKERS
    assert f"{start}\n{markdown_table()}\n{end}" in text, (
        "docs/parameters.md's table is stale: python -c \"from stereonet_ros.pipeline.parameters import "
        "update_markdown_table as u; u('docs/parameters.md')\"")
    rows = [line for line in markdown_table().splitlines()[2:]]
    assert [row.split("|")[1].strip().strip("`") for row in rows] == [spec.name for spec in PARAMETERS]
