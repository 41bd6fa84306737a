import pathlib

import pytest

from stereonet_ros.pipeline.parameters import PARAMETERS, load_params_file, read_params_file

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
    ("k: 5", "'k' = 5 is invalid: integer in \\[3, 4\\]"),
    ("precision: fp64", "one of: auto, fp32, fp16, bf16"),
    ("device: gpu", "auto, cpu, cuda or cuda:N"),
    ("k: three", "expected int"),
    ("kay: 3", "unknown parameter 'kay'"),
    ("refinement_levels: 4", "exceeds k=3"),
])
def test_invalid_values_name_the_problem(tmp_path, body, message):
    with pytest.raises(ValueError, match=message):
        load_params_file(write(tmp_path, f"/**:\n  ros__parameters:\n    {body}\n"))


def test_unreadable_file(tmp_path):
    with pytest.raises(ValueError, match="cannot read parameter file"):
        load_params_file(tmp_path / "absent.yaml")


def test_readme_parameter_table_matches_the_definitions():
    """Every parameter has one row in the README's table with its real default and whether it
    changes at run time, and the table lists nothing else: the two cannot drift apart."""
    text = (REPO / "README.md").read_text()
    table = text[text.index("| parameter | default | at run time | meaning |"):]
    rows = {}
    for line in table.splitlines()[2:]:
        if not line.startswith("| `"):
            break
        name, default, runtime = (cell.strip().strip("`") for cell in line.split("|")[1:4])
        rows[name] = (default, runtime)

    def shown(value):
        return ("true" if value else "false") if isinstance(value, bool) else ('""' if value == "" else str(value))
    assert rows == {spec.name: (shown(spec.default), "yes" if spec.runtime_changeable else "restart")
                    for spec in PARAMETERS}
