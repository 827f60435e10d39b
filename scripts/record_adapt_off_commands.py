#!/usr/bin/env python3
"""
Record the commands of a few supervised and unsupervised runs (adapt.mode off).

``test/test_adaptation.py::test_off_is_bit_for_bit_the_recorded_commands`` compares
today's code with them bit for bit: ``adapt.mode: off`` must be exactly the loop
without adaptation.  Rerun this only when the control law or the supervisor changes on
purpose (then the recording is the new reference).

Usage: ``python scripts/record_adapt_off_commands.py [test/data/commands_adapt_off.npz]``
"""

import os
import sys

HERE = os.path.dirname(os.path.abspath(__file__))
sys.path.insert(0, os.path.dirname(HERE))

import numpy as np  # noqa: E402

CASES = {
    'pd_step_supervised': ([], 'step', 2.0, True),
    'pid_ramp_noise_supervised': (['pid.kp=0.0053947', 'pid.kd=0.0005154', 'pid.ki=0.01411',
                                   'sensor.noise_std=0.2', 'sensor.seed=3'], 'ramp', 3.0, True),
    'pd_sine_unsupervised': (['sensor.noise_std=0.1'], 'sine', 2.0, False),
    'pd_unstable_supervised': (['plant.stiffness=12000', 'safety.allow_low_margin=true',
                                'sensor.noise_std=0.2'], 'ramp', 3.0, True),
}
"""name -> (``--set`` items, scenario, duration [s], supervised)."""

DEFAULT_OUT = os.path.join(os.path.dirname(HERE), 'test', 'data', 'commands_adapt_off.npz')


def run_case(name):
    """Return the normal-velocity commands of case ``name`` (ndarray, one per sample)."""
    from forcectl_ros.base.params import load_parameters
    from forcectl_ros.runtime.simulation import simulate

    assignments, scenario, duration, supervised = CASES[name]
    result = simulate(load_parameters(None, assignments), scenario, duration,
                      supervised=supervised)
    return result.command


def main(argv=None):
    """Write the recording; return the exit status."""
    argv = sys.argv[1:] if argv is None else argv
    out = argv[0] if argv else DEFAULT_OUT
    np.savez_compressed(out, **{name: run_case(name) for name in CASES})
    print(f'{out}: {", ".join(CASES)}')
    return 0


if __name__ == '__main__':
    sys.exit(main())
