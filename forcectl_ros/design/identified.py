"""
The identification document: ``forcectl identify --json`` and the reply of ``~/identify``.

Apart from :mod:`forcectl_ros.design.documents` (which re-exports it) so that the
controller node, which answers ``~/identify``, does not import the design code
(``scipy.signal``, ``scipy.stats``: half a second of every start) to build it.
"""

import dataclasses

__all__ = ['IDENTIFIED_KEYS', 'identification_summary', 'refusal_document']


def _asdict(obj):
    if dataclasses.is_dataclass(obj) and not isinstance(obj, type):
        return dataclasses.asdict(obj)
    return dict(obj)


IDENTIFIED_KEYS = ('plant.stiffness', 'plant.delay', 'plant.robot_time_constant')
"""The parameters an identification sets (flat keys of :func:`identification_summary`)."""


def _critical(point):
    if point is None:
        return None
    return {'ultimate_frequency': point.ultimate_frequency,
            'ultimate_gain': point.ultimate_gain, 'ultimate_period': point.ultimate_period}


def _loop_margins(margins, discrete, rate):
    document = margins.to_dict()
    document['stable'] = margins.stable
    document['discrete'] = {
        'rate': rate, 'gain_margin': discrete.gain_margin,
        'gain_margin_db': discrete.gain_margin_db,
        'phase_margin_deg': discrete.phase_margin_deg,
        'phase_crossover_frequency': discrete.phase_crossover_frequency,
        'gain_crossover_frequency': discrete.gain_crossover_frequency,
        'stiffness_max': discrete.stiffness_max, 'stable': discrete.stable}
    return document


def identification_summary(result, *, excitation=None, source=None):
    """
    Build the identification document: ``forcectl identify --json``, ``~/identify``'s reply.

    Parameters
    ----------
    result : forcectl_ros.analysis.identification.LoopIdentification
    excitation : forcectl_ros.runtime.excitation.ExcitationRecord, optional
        How the experiment ran (the node's ``~/identify``).
    source : str, optional
        Where the record came from (a bag, a CSV, ``~/identify``).

    Returns
    -------
    dict
        ``plant.stiffness``, ``plant.delay``, ``plant.robot_time_constant`` (the identified
        values, flat keys; ``None`` when the data did not excite the loop),
        ``uncertainty`` (the same keys and ``offset``: standard uncertainties),
        ``offset`` (``F0`` [N]), ``fit.rms_percent``, ``fit.samples``, ``fit.excited``,
        ``fit.reason``, ``fit.robot_model``, ``fit.rms`` [N], ``fit.noise_std`` [N] and
        ``fit.residual_ratio`` (the residual against the sensor noise), ``fit.segments``,
        ``fit.correlation`` (of K, T, tau), ``margins`` (of the configured gains on the
        identified plant: continuous with the exact delay, ``discrete`` as the law runs,
        ``gain_margin_std``, and ``configured``: the same on the configured plant),
        ``critical`` (the identified loop's own ``w_u`` [rad/s] and ``K_u`` [(m/s)/N],
        sampled, and ``continuous``), ``relay`` (the relay analysis, or ``None``),
        ``excitation`` and ``source``.
    """
    fit = result.fit
    excited = bool(fit.excited)

    def value(number):
        return float(number) if excited else None

    document = {
        'plant.stiffness': value(fit.stiffness),
        'plant.delay': value(fit.delay),
        'plant.robot_time_constant': value(fit.robot_time_constant),
        'uncertainty': {
            'plant.stiffness': value(fit.stiffness_std),
            'plant.delay': value(fit.delay_std),
            'plant.robot_time_constant': value(fit.robot_time_constant_std),
            'offset': value(fit.offset_std),
        },
        'offset': value(fit.offset),
        'fit.rms_percent': fit.rms_percent,
        'fit.samples': int(fit.samples),
        'fit.excited': excited,
        'fit.reason': fit.reason,
        'fit.robot_model': fit.robot,
        'fit.rms': fit.rms,
        'fit.noise_std': fit.noise_std,
        'fit.residual_ratio': fit.residual_ratio,
        'fit.segments': int(fit.segments),
        'fit.correlation': [list(row) for row in fit.correlation] if excited else None,
        'margins': None,
        'critical': None,
        'relay': None,
    }
    if excited:
        margins = _loop_margins(result.margins, result.discrete, result.rate)
        margins['gain_margin_std'] = result.gain_margin_std
        margins['configured'] = _loop_margins(result.configured_margins,
                                              result.configured_discrete, result.rate)
        margins['configured']['plant'] = _asdict(result.configured)
        document['margins'] = margins
        document['critical'] = dict(_critical(result.critical),
                                    continuous=_critical(result.critical_continuous))
    if result.relay is not None:
        document['relay'] = _asdict(result.relay)
    document['gains'] = {'kp': result.gains.kp, 'kd': result.gains.kd, 'ki': result.gains.ki}
    if excitation is not None:
        document['excitation'] = {
            'method': excitation.method, 'status': excitation.status,
            'reason': excitation.reason, 'samples': int(excitation.samples),
            'duration': (excitation.end - excitation.start) if excitation.samples else 0.0,
            'amplitude': excitation.amplitude, 'max_deviation': excitation.max_deviation,
            'setpoint': excitation.setpoint}
    if source is not None:
        document['source'] = source
    return document


def refusal_document(reason):
    """
    Build the identification document of a request that could not run (``~/identify``).

    The keys of :func:`identification_summary` with no values, ``fit.excited`` false and
    ``fit.reason`` ``'refused: <reason>'``, so one parser reads every reply.
    """
    return {
        **{key: None for key in IDENTIFIED_KEYS},
        'uncertainty': {key: None for key in (*IDENTIFIED_KEYS, 'offset')},
        'offset': None, 'fit.rms_percent': None, 'fit.samples': 0, 'fit.excited': False,
        'fit.reason': f'refused: {reason}', 'fit.robot_model': None, 'fit.rms': None,
        'fit.noise_std': None, 'fit.residual_ratio': None,
        'fit.segments': 0, 'fit.correlation': None, 'margins': None, 'critical': None,
        'relay': None, 'refused': reason,
    }
