"""
Declarative ROS parameters: one table per node gives type, default, unit, range and checks.

The same table declares the parameters (with descriptors, so ``ros2 param describe`` explains
them), validates every change in an on-set-parameters callback (a rejected value comes back with
a reason naming the parameter and the rule), and is what the config YAML files document.
"""

from dataclasses import dataclass
import math
from typing import Any, Callable, Dict, Optional, Sequence

from rcl_interfaces.msg import (FloatingPointRange, IntegerRange, ParameterDescriptor,
                                SetParametersResult)
from rclpy.parameter import Parameter

# A check gets the new value and the node's pending values (name -> value) and returns a
# rejection reason, or None when the value is fine.
Check = Callable[[Any, Dict[str, Any]], Optional[str]]

_ARRAY_TYPES = {
    str: Parameter.Type.STRING_ARRAY,
    float: Parameter.Type.DOUBLE_ARRAY,
    int: Parameter.Type.INTEGER_ARRAY,
}


@dataclass(frozen=True)
class Spec:
    """
    One parameter.

    :param name: parameter name.
    :param default: default value; its Python type fixes the ROS type (a list needs
        ``item_type``).
    :param description: meaning and unit, shown by ``ros2 param describe``.
    :param item_type: element type of a list parameter (str, float, int).
    :param minimum: inclusive lower bound for numbers (a FloatingPointRange / IntegerRange).
    :param maximum: inclusive upper bound for numbers.
    :param positive: the value must be > 0 (ROS ranges are inclusive, so this is a check).
    :param choices: allowed values of a string.
    :param read_only: True when a change needs a restart of the node.
    :param check: extra validation, see :data:`Check`.
    """

    name: str
    default: Any
    description: str
    item_type: Optional[type] = None
    minimum: Optional[float] = None
    maximum: Optional[float] = None
    positive: bool = False
    choices: Sequence[str] = ()
    read_only: bool = False
    check: Optional[Check] = None

    def descriptor(self) -> ParameterDescriptor:
        """Build the ParameterDescriptor announced for this parameter."""
        constraints = []
        if self.positive:
            constraints.append('> 0')
        if self.choices:
            constraints.append('one of ' + ', '.join(self.choices))
        descriptor = ParameterDescriptor(
            name=self.name, description=self.description, read_only=self.read_only,
            additional_constraints='; '.join(constraints))
        minimum = 0.0 if self.positive and self.minimum is None else self.minimum
        if minimum is not None or self.maximum is not None:
            if isinstance(self.default, float):
                descriptor.floating_point_range = [FloatingPointRange(
                    from_value=-math.inf if minimum is None else float(minimum),
                    to_value=math.inf if self.maximum is None else float(self.maximum),
                    step=0.0)]
            elif isinstance(self.default, int) and not isinstance(self.default, bool):
                descriptor.integer_range = [IntegerRange(
                    from_value=-2 ** 63 if minimum is None else int(minimum),
                    to_value=2 ** 63 - 1 if self.maximum is None else int(self.maximum),
                    step=1)]
        return descriptor

    def _is_list(self) -> bool:
        return isinstance(self.default, (list, tuple))

    def ros_type(self) -> Parameter.Type:
        """Return the ROS parameter type of this parameter."""
        if self._is_list():
            return _ARRAY_TYPES[self.item_type]
        return Parameter.Type.from_parameter_value(self.default)

    def initial_value(self):
        """Return the default with list items coerced to ``item_type``."""
        if self._is_list():
            return [self.item_type(v) for v in self.default]
        return self.default

    def validate(self, value, pending: Dict[str, Any]) -> Optional[str]:
        """Return why ``value`` is not acceptable for this parameter, or None."""
        if value is None:
            if not self._is_list():
                return None
            # An empty list given at start-up (``-p dims:=[]``) carries no element type and
            # arrives unset: it is an empty list, checked as one.
            value = []
        if isinstance(value, float) and not math.isfinite(value):
            return f'{self.name} must be finite, got {value}'
        if isinstance(value, (list, tuple)) and any(
                isinstance(v, float) and not math.isfinite(v) for v in value):
            return f'{self.name} must be finite, got {list(value)}'
        if self.positive and not value > 0:
            return f'{self.name} must be > 0, got {value}'
        if self.minimum is not None and value < self.minimum:
            return f'{self.name} must be >= {self.minimum}, got {value}'
        if self.maximum is not None and value > self.maximum:
            return f'{self.name} must be <= {self.maximum}, got {value}'
        if self.choices and value not in self.choices:
            return f'{self.name} must be one of {", ".join(self.choices)}, got {value!r}'
        if self.check is not None:
            return self.check(value, pending)
        return None


class ParameterTable:
    """
    Declares a node's parameters from specs and validates every later change.

    After construction, ``values`` (name -> value) always holds the accepted values; nodes read
    it instead of calling get_parameter in hot paths. ``on_change`` callbacks run after a change
    was accepted, with the names that changed.
    """

    def __init__(self, node, specs: Sequence[Spec]):
        self._node = node
        self._specs = {spec.name: spec for spec in specs}
        self.values: Dict[str, Any] = {}
        self._listeners = []
        # Registered before declaring, so values from the command line or a params file go
        # through the same checks as run-time changes.
        node.add_on_set_parameters_callback(self._on_set)
        node.add_post_set_parameters_callback(self._on_post_set)
        for spec in specs:
            value = spec.initial_value()
            if value == []:
                # An empty list carries no element type: declare the type, then set it typed.
                node.declare_parameter(spec.name, spec.ros_type(), spec.descriptor())
                if node.get_parameter_or(spec.name).value is None:
                    if spec.read_only:   # cannot be set any more: it stays 'not set' = []
                        self.values[spec.name] = []
                    else:
                        node.set_parameters([Parameter(spec.name, spec.ros_type(), [])])
            else:
                node.declare_parameter(spec.name, value, spec.descriptor())

    def __getitem__(self, name: str):
        return self.values[name]

    def on_change(self, callback: Callable[[Sequence[str]], None]) -> None:
        """Call ``callback(names)`` after each accepted change of any parameter."""
        self._listeners.append(callback)

    def _on_set(self, parameters) -> SetParametersResult:
        pending = dict(self.values)
        pending.update({p.name: p.value for p in parameters})
        for parameter in parameters:
            spec = self._specs.get(parameter.name)
            if spec is None:
                continue  # e.g. use_sim_time, handled by rclpy
            reason = spec.validate(parameter.value, pending)
            if reason is not None:
                return SetParametersResult(successful=False, reason=reason)
        return SetParametersResult(successful=True)

    def _on_post_set(self, parameters) -> None:
        names = []
        for parameter in parameters:
            if parameter.name in self._specs:
                value = parameter.value
                if value is None and self._specs[parameter.name]._is_list():
                    value = []
                self.values[parameter.name] = list(value) if isinstance(
                    value, (list, tuple)) or type(value).__name__ == 'array' else value
                names.append(parameter.name)
        # Listeners run only once every parameter has a value (not during declaration).
        if names and len(self.values) == len(self._specs):
            for listener in self._listeners:
                listener(names)


def declare_or_exit(node, specs: Sequence[Spec]) -> ParameterTable:
    """Declare ``specs`` on ``node``; on an invalid start-up value log the reason and exit(2)."""
    from rclpy.exceptions import InvalidParameterTypeException, InvalidParameterValueException
    try:
        return ParameterTable(node, specs)
    except (InvalidParameterValueException, InvalidParameterTypeException) as error:
        node.get_logger().fatal(f'invalid parameter: {error}')
        raise SystemExit(2) from None


def markdown_table(specs: Sequence[Spec]) -> str:
    """Return the markdown table of ``specs``: name, default, meaning (with unit), restart."""
    lines = ['| parameter | default | meaning | |', '|---|---|---|---|']
    for spec in specs:
        default = repr(spec.default) if isinstance(spec.default, str) else spec.default
        lines.append(f'| `{spec.name}` | `{default}` | {spec.description} '
                     f'| {"restart" if spec.read_only else ""} |')
    return '\n'.join(lines)


def parameters_page() -> str:
    """Return docs/parameters.md: every node's parameters from their Specs."""
    from cvf_ros.nodes import policy_node, sim_node, trainer_node

    parts = ['# Node parameters', '',
             'Generated from the parameter declarations by `python -m cvf_ros.nodes.params > '
             'docs/parameters.md`', '(a test checks it is current). "restart": read at '
             'start-up only; the others apply at once', '(`ros2 param set`). Defaults are '
             'also in `config/*.yaml`.', '']
    for title, module in (('trainer_node (`cvf_trainer`)', trainer_node),
                          ('policy_node (`cvf_policy`)', policy_node),
                          ('sim_node (`cvf_sim`)', sim_node)):
        parts += [f'## {title}', '', markdown_table(module.PARAMETERS), '']
    return '\n'.join(parts)


if __name__ == '__main__':
    print(parameters_page(), end='')
