"""
The parameter schema on an rclpy node: declare, read and validate at run time.

:class:`NodeParameters` declares every schema key of a scope with a
``ParameterDescriptor`` (description, type, range, read-only), reads the
start values through :func:`forcectl_ros.base.params.resolve` (so ``-p``,
``--params-file`` and ``parameter_overrides=`` get the CLI's checks and
messages), and guards later changes with the schema's own rules in an
on-set callback that returns ``SetParametersResult(successful=False,
reason=...)`` and never raises.

Every refusal reads ``<key>: <rule>`` in the schema's words.  rclpy checks a
request against the descriptors (read-only, type, range) and the declared names
*before* any callback, with messages of its own ("Parameter plant.stiffness out
of range Min: 0.0", "Wrong parameter type", and for an unknown name
"undeclared parameter(s): []", its generator already consumed); so
:class:`NodeParameters` answers the parameter services' requests itself first
(:meth:`NodeParameters.refusal`) and hands only a request it accepts to rclpy.
"""

import difflib
import math

from rcl_interfaces.msg import (
    FloatingPointRange,
    IntegerRange,
    ParameterDescriptor,
    ParameterType,
    SetParametersResult,
)
from rclpy.parameter import Parameter

from ..base.errors import ForceCtlError, UnknownParameterError
from ..base.params import SCHEMA, coerce_value, resolve, specs_for, validate_value

__all__ = ['NodeParameters', 'descriptor_for', 'ROS_BUILTIN_PARAMETERS']

ROS_BUILTIN_PARAMETERS = frozenset({'use_sim_time', 'start_type_description_service'})
"""Parameters rclpy itself declares; they are not schema keys and are left alone."""

_INT64_MAX = 2 ** 63 - 1
_ROS_TYPE = {
    float: ParameterType.PARAMETER_DOUBLE,
    int: ParameterType.PARAMETER_INTEGER,
    bool: ParameterType.PARAMETER_BOOL,
    str: ParameterType.PARAMETER_STRING,
    tuple: ParameterType.PARAMETER_DOUBLE_ARRAY,
}


def _is_builtin(name):
    return name in ROS_BUILTIN_PARAMETERS or name.startswith('qos_overrides.')


def descriptor_for(spec, *, read_only=False):
    """
    Build the ``ParameterDescriptor`` of one schema key.

    Parameters
    ----------
    spec : forcectl_ros.base.params.ParamSpec
        The key's schema entry.
    read_only : bool
        Whether the key can only be set at start.

    Returns
    -------
    rcl_interfaces.msg.ParameterDescriptor
        With the description, the rule as ``additional_constraints``, the type
        and, for bounded numbers, an inclusive ``floating_point_range`` or
        ``integer_range`` (strict bounds and cross-key rules are checked by the
        on-set callback).
    """
    constraints = spec.rule_text()
    if read_only:
        constraints += '; read-only: set it at start (-p or --params-file)'
    descriptor = ParameterDescriptor(
        name=spec.name, type=_ROS_TYPE[spec.type], description=spec.description,
        additional_constraints=constraints, read_only=read_only)
    if spec.minimum is None and spec.maximum is None:
        return descriptor
    if spec.type is float:
        low = -math.inf if spec.minimum is None else float(spec.minimum)
        high = math.inf if spec.maximum is None else float(spec.maximum)
        descriptor.floating_point_range = [
            FloatingPointRange(from_value=low, to_value=high, step=0.0)]
    elif spec.type is int:
        low = -_INT64_MAX - 1 if spec.minimum is None else math.ceil(spec.minimum)
        high = _INT64_MAX if spec.maximum is None else math.floor(spec.maximum)
        descriptor.integer_range = [IntegerRange(from_value=int(low), to_value=int(high), step=0)]
    return descriptor


class NodeParameters:
    """
    The schema keys of one program, declared on a node and kept valid.

    Parameters
    ----------
    node : rclpy.node.Node
        The node to declare the parameters on (its overrides are the start values).
    scope : str
        ``'force_controller'``, ``'sim_plant'`` or ``'force_design'``.
    read_only : iterable of str, optional
        Keys that cannot change after start (e.g. the message type of a topic).
    check : callable, optional
        ``check(params, changed)`` with the candidate :class:`ParameterSet` and the
        tuple of changed keys; raises :class:`forcectl_ros.base.errors.ParameterError`
        to refuse (e.g. gains with a low gain margin).  Also called at start with
        every key as changed.
    on_change : callable, optional
        ``on_change(params, changed)`` after a successful run-time change.

    Raises
    ------
    ForceCtlError
        At start, for an unknown key, a value of the wrong type or a broken rule
        (the message names the key), or when ``check`` refuses the start values.

    Notes
    -----
    Keys of other programs' scopes given to this node (one parameters file for
    every node) are type-checked but not declared.  Integers given for float
    keys (``ros2 param set ... force_setpoint 40``) are accepted as floats.
    """

    def __init__(self, node, scope, *, read_only=(), check=None, on_change=None):
        self._node = node
        self.scope = scope
        self._specs = specs_for(scope)
        self.read_only = frozenset(read_only)
        unknown_read_only = self.read_only - set(self._specs)
        if unknown_read_only:
            raise ValueError(f'read_only keys not in scope {scope}: {sorted(unknown_read_only)}')
        self._check = check
        self._on_change = on_change
        start = {}
        # rclpy keeps the -p/--params-file/parameter_overrides values of this node here.
        for name, parameter in getattr(node, '_parameter_overrides', {}).items():
            if _is_builtin(name):
                continue
            if name not in SCHEMA:
                hint = difflib.get_close_matches(name, list(SCHEMA), n=1)
                raise UnknownParameterError(name, hint[0] if hint else '')
            start[name] = parameter.value
        self._params = resolve(start, scope)
        if check is not None:
            check(self._params, tuple(self._params))
        arrays = []
        for name, spec in self._specs.items():
            descriptor = descriptor_for(spec, read_only=name in self.read_only)
            if spec.type is tuple:
                # A list default (maybe empty) has no type of its own in rclpy: declare the
                # type, then set the value (an empty list would declare a byte array).
                if name in self.read_only:
                    raise ValueError(f'{name}: a list parameter cannot be read-only')
                node.declare_parameter(name, Parameter.Type.DOUBLE_ARRAY, descriptor,
                                       ignore_override=True)
                arrays.append(Parameter(name, Parameter.Type.DOUBLE_ARRAY,
                                        list(self._params[name])))
            else:
                node.declare_parameter(name, self._params[name], descriptor,
                                       ignore_override=True)
        if arrays:
            node.set_parameters(arrays)
        node.add_pre_set_parameters_callback(self._pre_set)
        node.add_on_set_parameters_callback(self._on_set)
        node.add_post_set_parameters_callback(self._post_set)
        # The parameter services call node.set_parameters_atomically() for every request
        # (SetParameters one parameter at a time): answer a refusal there, in the schema's
        # words, before rclpy's descriptor checks and its undeclared-name exception.
        rclpy_set = node.set_parameters_atomically

        def set_parameters_atomically(parameter_list):
            refusal = self.refusal(parameter_list)
            return refusal if refusal is not None else rclpy_set(parameter_list)

        set_parameters_atomically.__doc__ = rclpy_set.__doc__
        node.set_parameters_atomically = set_parameters_atomically

    @property
    def params(self):
        """The current validated values (:class:`forcectl_ros.base.params.ParameterSet`)."""
        return self._params

    def __getitem__(self, key):
        return self._params[key]

    def refusal(self, parameters):
        """
        Judge a set request by the schema before rclpy does.

        Parameters
        ----------
        parameters : list of rclpy.parameter.Parameter

        Returns
        -------
        SetParametersResult or None
            A refusal naming the first bad key (unknown name, another program's key,
            read-only, wrong type, broken rule), or ``None`` to go on (cross-key rules and
            the node's own check follow in the on-set callback).
        """
        for parameter in parameters:
            name = parameter.name
            if _is_builtin(name):
                continue
            try:
                if name not in self._specs:
                    if name in SCHEMA:
                        readers = ', '.join(sorted(SCHEMA[name].scopes))
                        raise ForceCtlError(f'{name}: not a parameter of {self.scope} '
                                            f'(read by {readers})')
                    hint = difflib.get_close_matches(name, list(self._specs), n=1)
                    raise UnknownParameterError(name, hint[0] if hint else '')
                if name in self.read_only:
                    raise ForceCtlError(f'{name}: read-only: set it at start (-p or '
                                        '--params-file)')
                if parameter.type_ == Parameter.Type.NOT_SET:
                    raise ForceCtlError(f'{name}: cannot be undeclared')
                validate_value(name, coerce_value(name, parameter.value))
            except ForceCtlError as error:
                return SetParametersResult(successful=False, reason=str(error))
        return None

    def _pre_set(self, parameters):
        # Accept an integer for a float key: 'ros2 param set ... force_setpoint 40', and an
        # integer (or empty, typed as bytes) list for a list of floats: '[1, 2]', '[]'.
        result = []
        for parameter in parameters:
            spec = self._specs.get(parameter.name)
            if (spec is not None and spec.type is float
                    and parameter.type_ == Parameter.Type.INTEGER):
                parameter = Parameter(parameter.name, Parameter.Type.DOUBLE,
                                      float(parameter.value))
            elif (spec is not None and spec.type is str and spec.choices
                  and parameter.type_ == Parameter.Type.BOOL):
                # 'ros2 param set ... adapt.mode off': YAML made a boolean of the word.
                try:
                    word = coerce_value(parameter.name, parameter.value)
                except ForceCtlError:
                    word = None
                if word is not None:
                    parameter = Parameter(parameter.name, Parameter.Type.STRING, word)
            elif (spec is not None and spec.type is tuple
                  and parameter.type_ in (Parameter.Type.INTEGER_ARRAY,
                                          Parameter.Type.BYTE_ARRAY)
                  and all(isinstance(v, int) and not isinstance(v, bool)
                          for v in parameter.value)):
                parameter = Parameter(parameter.name, Parameter.Type.DOUBLE_ARRAY,
                                      [float(v) for v in parameter.value])
            result.append(parameter)
        return result

    def _candidate(self, parameters):
        merged = dict(self._params)
        changed = []
        for parameter in parameters:
            name = parameter.name
            if name not in self._specs:
                continue
            if parameter.type_ == Parameter.Type.NOT_SET:
                raise UnknownParameterError(name) from None
            value = coerce_value(name, parameter.value)
            validate_value(name, value)
            merged[name] = value
            changed.append(name)
        return resolve(merged, self.scope), tuple(changed)

    def _on_set(self, parameters):
        try:
            candidate, changed = self._candidate(parameters)
            if changed and self._check is not None:
                self._check(candidate, changed)
        except ForceCtlError as error:
            return SetParametersResult(successful=False, reason=str(error))
        except Exception as error:  # noqa: BLE001 - an on-set callback must never raise
            names = ', '.join(p.name for p in parameters)
            return SetParametersResult(successful=False, reason=f'{names}: {error}')
        return SetParametersResult(successful=True)

    def _post_set(self, parameters):
        try:
            candidate, changed = self._candidate(parameters)
        except ForceCtlError as error:  # already accepted by _on_set: cannot happen
            self._node.get_logger().error(f'parameter update not applied: {error}')
            return
        if not changed:
            return
        self._params = candidate
        if self._on_change is not None:
            try:
                self._on_change(candidate, changed)
            except Exception as error:  # noqa: BLE001 - keep the node alive, say what failed
                self._node.get_logger().error(
                    f'applying {", ".join(changed)} failed: {type(error).__name__}: {error}')
