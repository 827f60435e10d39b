"""
JSON encoding shared by ``forcectl ... --json`` and the design service.

Pure Python (numpy is optional): dataclasses become objects, numpy scalars
and arrays become numbers and lists, tuples become lists, and the
non-finite floats JSON cannot hold become strings: ``inf`` -> ``"inf"``,
``-inf`` -> ``"-inf"``, ``nan`` -> ``"nan"`` (``float()`` reads them back).
"""

import dataclasses
import enum
import json
import math
from collections.abc import Mapping

__all__ = ['to_jsonable', 'to_json', 'NON_FINITE']

NON_FINITE = {math.inf: 'inf', -math.inf: '-inf'}
"""Strings written for the infinite floats (NaN is written as ``"nan"``)."""


def _float(value):
    if math.isnan(value):
        return 'nan'
    if math.isinf(value):
        return NON_FINITE[value]
    return value


def to_jsonable(obj):
    """
    Convert an object into plain JSON types (dict, list, str, int, float, bool, None).

    Parameters
    ----------
    obj : object
        A dataclass instance, mapping, sequence, numpy array or scalar, enum,
        or a plain JSON value.

    Returns
    -------
    object
        The same content with only JSON types and no non-finite float.

    Raises
    ------
    TypeError
        For an object with no JSON meaning (e.g. a function).
    """
    if obj is None or isinstance(obj, (bool, str)):
        return obj
    if isinstance(obj, int):
        return int(obj)
    if isinstance(obj, float):
        return _float(float(obj))
    if isinstance(obj, enum.Enum):
        return to_jsonable(obj.value)
    if dataclasses.is_dataclass(obj) and not isinstance(obj, type):
        return {f.name: to_jsonable(getattr(obj, f.name)) for f in dataclasses.fields(obj)}
    if isinstance(obj, Mapping):
        return {str(key): to_jsonable(value) for key, value in obj.items()}
    if isinstance(obj, (list, tuple, set, frozenset)):
        items = sorted(obj, key=repr) if isinstance(obj, (set, frozenset)) else obj
        return [to_jsonable(item) for item in items]
    tolist = getattr(obj, 'tolist', None)  # numpy arrays and scalars
    if callable(tolist):
        converted = tolist()
        if converted is obj:
            raise TypeError(f'cannot convert {type(obj).__name__} to JSON')
        if isinstance(converted, complex):
            return {'real': _float(converted.real), 'imag': _float(converted.imag)}
        return to_jsonable(converted)
    if isinstance(obj, complex):
        return {'real': _float(obj.real), 'imag': _float(obj.imag)}
    raise TypeError(f'cannot convert {type(obj).__name__} to JSON')


def to_json(obj, *, indent=None, sort_keys=False):
    """
    Encode an object as a JSON text (strict JSON: no ``Infinity``/``NaN`` tokens).

    Parameters
    ----------
    obj : object
        Anything :func:`to_jsonable` accepts.
    indent : int, optional
        Indentation of the text (``None``: one line).
    sort_keys : bool
        Sort object keys.

    Returns
    -------
    str
        The JSON document.
    """
    return json.dumps(to_jsonable(obj), indent=indent, sort_keys=sort_keys, allow_nan=False)
