"""Command-line `-p` assignments that a parameter file's own section of the node would
silently override (ROS 2 ranks `-p`, a wildcard, below a node's section)."""

from rclpy.parameter import Parameter

from mstrack_node.ros_parameters import node_section_keys, shadowed_command_line_parameters

PARAMS = """
/**:
  ros__parameters:
    noise_var: 0.1
world:
  ros__parameters:
    steps: 200
    step_period_s: 0.0
    positions: [1.0, 2.0]
"""


def _argv(params_file, *ros_args):
    return ["world_node", "--ros-args", "--params-file", str(params_file), *ros_args]


def test_a_p_that_the_world_section_sets_is_returned_typed(tmp_path):
    f = tmp_path / "run.yaml"
    f.write_text(PARAMS)
    argv = _argv(f, "-p", "step_period_s:=0.2", "-p", "steps:=10", "-p", "output_dir:=runs/x")
    found = {p.name: p for p in shadowed_command_line_parameters(argv, "world")}
    # noise_var (wildcard section) and output_dir (not in the file) rank as ROS 2 ranks them
    assert set(found) == {"step_period_s", "steps"}
    assert found["step_period_s"].type_ == Parameter.Type.DOUBLE
    assert found["step_period_s"].value == 0.2
    assert found["steps"].type_ == Parameter.Type.INTEGER and found["steps"].value == 10


def test_wildcard_only_keys_and_other_nodes_are_left_to_ros(tmp_path):
    f = tmp_path / "run.yaml"
    f.write_text(PARAMS)
    argv = _argv(f, "-p", "noise_var:=0.5", "--param", "steps:=10")
    assert [p.name for p in shadowed_command_line_parameters(argv, "world")] == ["steps"]
    assert shadowed_command_line_parameters(argv, "sensor_0") == []
    # a node renamed to `world` on the command line gets the world section's precedence
    renamed = _argv(f, "-r", "__node:=world", "-p", "steps:=3")
    assert [p.value for p in shadowed_command_line_parameters(renamed, "sensor_0")] == [3]


def test_a_value_that_is_not_yaml_is_text_and_the_last_assignment_wins(tmp_path):
    f = tmp_path / "run.yaml"
    f.write_text(PARAMS)
    argv = _argv(f, "-p", "steps:=abc", "-p", "positions:=[3.0, 4.0]", "-p", "steps:=7")
    found = {p.name: p for p in shadowed_command_line_parameters(argv, "world")}
    assert found["steps"].value == 7
    assert found["positions"].type_ == Parameter.Type.DOUBLE_ARRAY
    assert list(found["positions"].value) == [3.0, 4.0]
    assert {
        p.value for p in shadowed_command_line_parameters(_argv(f, "-p", "steps:=abc"), "world")
    } == {"abc"}


def test_section_keys_of_an_unreadable_or_odd_file_are_none(tmp_path):
    assert node_section_keys(str(tmp_path / "missing.yaml"), "world") == set()
    odd = tmp_path / "odd.yaml"
    odd.write_text("- a\n- b\n")
    assert node_section_keys(str(odd), "world") == set()
    slash = tmp_path / "slash.yaml"
    slash.write_text("/world:\n  ros__parameters:\n    seed: 3\n")
    assert node_section_keys(str(slash), "world") == {"seed"}
