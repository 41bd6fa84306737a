"""The ROS side of the parameter table (pipeline/parameters.py): declaring it on the node with
ROS descriptors, start values and run-time values as ROS tools send them (integers for decimals,
`ros2 param load`'s one request for a whole file), the checks of a run-time change, and the
values the node sets itself. The node (ros/node.py) decides what a change does."""

from __future__ import annotations

import threading
from typing import Any

from rcl_interfaces.msg import FloatingPointRange, IntegerRange, ParameterDescriptor, SetParametersResult
from rclpy.exceptions import ParameterException, ParameterNotDeclaredException
from rclpy.node import Node
from rclpy.parameter import Parameter
from rclpy.parameter_service import ParameterService

from stereonet_ros.pipeline.parameters import MODEL_PARAMETERS, PARAMETERS, SPECS, check_consistency

VARIANT_PARAMETERS = ("k", "refinement_levels", "weights")


def declare_parameters(node: Node) -> dict[str, Any]:
    """Declare every parameter of the one table (pipeline/parameters.py) on ``node``; their values,
    checked. A start value (YAML, -p) written as an integer for a decimal is that number; any other
    type or range error is a ValueError naming the parameter, the value and the expected form."""
    given = _start_values(node)
    values = {}
    for spec in PARAMETERS:
        descriptor = ParameterDescriptor(description=spec.description, additional_constraints=spec.constraints,
                                         read_only=False)
        if spec.integer_range:
            descriptor.integer_range = [IntegerRange(from_value=spec.integer_range[0],
                                                     to_value=spec.integer_range[1], step=1)]
        if spec.float_range:
            descriptor.floating_point_range = [FloatingPointRange(from_value=spec.float_range[0],
                                                                  to_value=spec.float_range[1], step=0.0)]
        # ROS enforces types and ranges on declaration; validate() adds choices and devices.
        try:
            value = node.declare_parameter(spec.name, spec.default, descriptor).value
        except ParameterException:  # rclpy's type or range refusal: said in the table's own terms
            raise ValueError(f"parameter '{spec.name}' = {given.get(spec.name)!r} is invalid: expected "
                             f"{spec.expected_form}") from None
        values[spec.name] = spec.validate(value)
    check_consistency(values)
    return values


def _start_values(node: Node) -> dict[str, Any]:
    """The values given at start (parameter files, -p, parameter_overrides) by name, with an
    integer given for a decimal parameter turned into that float where declare_parameter reads it.

    rclpy keeps them in Node._parameter_overrides and has no public way to read or adjust them
    before declaring; declaring a DOUBLE with an INTEGER start value raises
    InvalidParameterTypeException, and `input_scale: 1` is how people write YAML."""
    overrides = node._parameter_overrides
    for spec in PARAMETERS:
        given = overrides.get(spec.name)
        if given is not None and type(spec.coerce(given.value)) is not type(given.value):
            overrides[spec.name] = Parameter(spec.name, value=spec.coerce(given.value))
    return {name: parameter.value for name, parameter in overrides.items()}


def decimals_as_floats(parameters: list[Parameter]) -> list[Parameter]:
    """The pre-set callback: `ros2 param set /node input_scale 1` sends an INTEGER, which
    rclpy would refuse for a DOUBLE parameter before any callback sees it; set that number."""
    return [Parameter(p.name, value=SPECS[p.name].coerce(p.value)) if p.name in SPECS
            and p.type_ == Parameter.Type.INTEGER else p for p in parameters]


def validated_changes(parameters, current: dict[str, Any]) -> dict[str, Any]:
    """Name -> checked value for the node's parameters among ``parameters`` (``current``: the
    node's values now); ValueError names the first one refused (a value out of its choices, or a
    new value for one fixed for the node's life). A fixed parameter sent with its value as it is
    passes and is left out: `ros2 param load` sends a whole file, fixed parameters included."""
    changed = {}
    for parameter in parameters:
        spec = SPECS.get(parameter.name)
        if spec is None:
            continue
        value = spec.validate(parameter.value)
        if not spec.runtime_changeable:
            if value == current[parameter.name]:
                continue
            # Device, sync, QoS and transport are fixed for the node's life (they shape its topics
            # and threads): restart the node to change them.
            raise ValueError(f"'{parameter.name}' is fixed while the node runs ({current[parameter.name]!r}, "
                             f"asked {value!r}): restart the node with the new value")
        changed[parameter.name] = value
    return changed


def with_advice(reason: str, changed: dict[str, Any]) -> str:
    """A refused model change that set part of a variant (k, refinement_levels, weights) says how
    to set it whole: ros2 param set and rqt send one parameter a request."""
    if not set(VARIANT_PARAMETERS) & set(changed) or set(VARIANT_PARAMETERS) <= set(changed):
        return reason
    return (f"{reason}. To change a variant and its weights, set {', '.join(VARIANT_PARAMETERS)} in one request: "
            "`ros2 param load <node> <file.yaml>` with all three (this node applies the model parameters of "
            "one request together), or the node's set_parameters_atomically service")


class GroupingParameterService(ParameterService):
    """rclpy's parameter services, except that the model parameters of one set_parameters request
    are set together (one check, one switch), the others one at a time as rclpy does.

    `ros2 param load` sends a file's values in one set_parameters request, which rclpy applies one
    parameter at a time: k, refinement_levels and weights would each meet the other two's old
    values and be refused. Each parameter's result is the one of what it was set with."""

    def _set_parameters_callback(self, request, response):
        node = self._get_node()
        parameters = [Parameter.from_parameter_msg(message) for message in request.parameters]
        model = [parameter for parameter in parameters if parameter.name in MODEL_PARAMETERS]
        together = _set_atomically(node, model) if len(model) > 1 else None
        for parameter in parameters:
            grouped = together is not None and parameter.name in MODEL_PARAMETERS
            if grouped and not together.successful and _unchanged(node, parameter):
                # the group's refusal belongs to what changed: a file's unchanged values set nothing
                response.results.append(SetParametersResult(successful=True))
            elif grouped:
                response.results.append(together)
            elif _unchanged_read_only(node, parameter):
                # A dump (`ros2 param dump`) holds rclpy's read-only start_type_description_service:
                # its own value sets nothing, so loading the dump back is no error.
                response.results.append(SetParametersResult(successful=True))
            else:
                response.results.append(_set_atomically(node, [parameter]))
        return response


def _unchanged(node: Node, parameter: Parameter) -> bool:
    return (node.has_parameter(parameter.name)
            and node.get_parameter(parameter.name).get_parameter_value() == parameter.get_parameter_value())


def _unchanged_read_only(node: Node, parameter: Parameter) -> bool:
    return _unchanged(node, parameter) and node.describe_parameter(parameter.name).read_only


def _set_atomically(node: Node, parameters: list[Parameter]) -> SetParametersResult:
    try:
        return node.set_parameters_atomically(parameters)
    except ParameterNotDeclaredException as error:  # as rclpy's own service answers
        return SetParametersResult(successful=False, reason=str(error))


class OwnParameters:
    """Parameter values the node decides itself (a failed switch's revert, adaptation off), set on
    the executor thread (a guard condition wakes it) whichever thread decided them; a value the
    user set after the decision wins over it (counted per name)."""

    def __init__(self, node: Node) -> None:
        self._node = node
        self._lock = threading.Lock()
        self._user_sets: dict[str, int] = {}  # name -> times the user set it
        self._pending: list[tuple[dict[str, Any], dict[str, int]]] = []
        self._local = threading.local()  # .active: this thread is setting the node's own values
        self._guard = node.create_guard_condition(self.apply_pending)

    def active(self) -> bool:
        return getattr(self._local, "active", False)

    def user_set(self, changed: dict[str, Any]) -> None:
        with self._lock:
            for name in changed:
                self._user_sets[name] = self._user_sets.get(name, 0) + 1

    def set(self, values: dict[str, Any]) -> None:
        """Any thread: ``values`` are set on the executor thread soon."""
        with self._lock:
            self._pending.append((dict(values), {name: self._user_sets.get(name, 0) for name in values}))
        self._guard.trigger()

    def apply_pending(self) -> None:
        """The guard condition's callback, on the executor thread (or in the node's constructor)."""
        with self._lock:
            pending, self._pending = self._pending, []
            values = {name: value for batch, seen in pending for name, value in batch.items()
                      if self._user_sets.get(name, 0) == seen[name]}
        if not values:
            return
        self._node.params.update(values)
        self._local.active = True
        try:
            self._node.set_parameters([Parameter(name, value=value) for name, value in values.items()])
        finally:
            self._local.active = False
