"""
The estimator's settings that users set, described once.

``cvf train``'s flags and the trainer node's parameters (and so docs/parameters.md and
config/trainer_node.yaml, which a test checks against them) are made from :data:`SETTINGS`;
their defaults are those of ``ContractingVectorField.__init__``. A ROS parameter cannot be
None, so a setting that is chosen from the data when None (``bandwidth``, ``regularization``)
or drawn anew (``seed``) has a parameter value that stands for None (:attr:`Setting.unset`).
"""

from dataclasses import dataclass
import inspect
from typing import Optional

from cvf_ros.learning.cone_program import SOLVER_NAMES
from cvf_ros.learning.features import KERNELS

AVERAGE_CHOICES = {'auto': 'auto', 'true': True, 'false': False}


@dataclass(frozen=True)
class Setting:
    """
    One constructor argument of ``ContractingVectorField`` as users see it.

    :param name: the argument (the parameter's name; the flag is ``--name-with-dashes``).
    :param kind: int, float or str.
    :param text: what it means, with its unit.
    :param choices: the values allowed (str settings).
    :param unset: the parameter's default standing for None, or None when None is no value.
    :param unset_text: which parameter values stand for None, and what None means.
    :param unset_below: parameter values below this stand for None (``inclusive``: and
        equal to it).
    :param minimum: smallest value allowed (None: any).
    :param maximum: largest value allowed (None: any).
    """

    name: str
    kind: type
    text: str
    choices: tuple = ()
    unset: Optional[object] = None
    unset_text: str = ''
    unset_below: Optional[float] = None
    inclusive: bool = False
    minimum: Optional[float] = None
    maximum: Optional[float] = None

    @property
    def default(self):
        """Return the constructor's default value (None: chosen from the data, a new seed)."""
        return _constructor_defaults()[self.name]

    @property
    def parameter_default(self):
        """Return the default as a ROS parameter value (never None)."""
        value = self.default
        if value is None:
            return self.unset
        if self.name == 'average':
            return next(k for k, v in AVERAGE_CHOICES.items() if v == value)
        return self.kind(value)

    def from_parameter(self, value):
        """Return the constructor value of a ROS parameter value."""
        if self.name == 'average':
            return AVERAGE_CHOICES[value]
        if self.unset_below is not None and (
                value < self.unset_below or (self.inclusive and value == self.unset_below)):
            return None
        return value

    def from_flag(self, value):
        """
        Return the constructor value of a ``cvf train`` flag's value.

        Flags are the constructor's values themselves (a flag not given is its default,
        None included), so a value out of range is refused by the estimator, with the reason.
        """
        return AVERAGE_CHOICES[value] if self.name == 'average' else value

    @property
    def description(self) -> str:
        """Return the help text with what stands for None."""
        return self.text + (f' {self.unset_text[0].upper()}{self.unset_text[1:]}.'
                            if self.unset_text else '')


SETTINGS = (
    Setting('kernel', str, 'Matrix-valued kernel: curl_free (a gradient field), '
            'gaussian_separable, or auto (chosen by held-out validation).',
            choices=('auto',) + KERNELS),
    Setting('n_features', int, 'Number of random Fourier features D.', minimum=1,
            maximum=100000),
    Setting('bandwidth', float, 'Kernel bandwidth in units of the RMS distance of the '
            'demonstrations to the goal.', unset=0.0, unset_text='0 = chosen from the data',
            unset_below=0.0, inclusive=True, minimum=0.0),
    Setting('regularization', float, 'Ridge weight lambda relative to the mean squared '
            'demonstrated velocity (0 is no regularisation).', unset=-1.0,
            unset_text='negative = chosen from the data', unset_below=0.0),
    Setting('average', str, "Fit the demonstrations' phase-aligned average: auto (when they "
            'repeat one motion), true, or false (all their samples).',
            choices=tuple(AVERAGE_CHOICES)),
    Setting('tube_radius', float, 'Contraction points moved up to this far from the fitted '
            'samples, in units of the RMS distance to the goal; 0 = at the samples.',
            minimum=0.0),
    Setting('tau', float, 'Contraction rate in units of 1 / (mean demonstration duration).',
            minimum=0.0),
    Setting('n_contraction_points', int, 'Points where the contraction constraint is imposed; '
            '0 = plain regression.', minimum=0, maximum=100000),
    Setting('slack_penalty', float, 'Weight of the constraint slack; <= 0 makes the '
            'contraction constraints hard (the solve can then be infeasible).'),
    Setting('seed', int, 'Seed of the random features and contraction points.', unset=-1,
            unset_text='-1 = a new one for each fit (kept in the model)', unset_below=0,
            minimum=-1),
    Setting('solver', str, 'Cone program solver: auto (by the problem size), scs, ipm (the '
            'interior-point method written for the program), clarabel or cvxpy-scs.',
            choices=SOLVER_NAMES),
)


def _constructor_defaults() -> dict:
    from cvf_ros.learning.field import ContractingVectorField
    return {name: p.default for name, p in
            inspect.signature(ContractingVectorField.__init__).parameters.items()}


def estimator_settings(values: dict, source: str = 'parameter') -> dict:
    """
    Return constructor arguments from parameter (or ``source='flag'``) values by name.

    Names not in :data:`SETTINGS` are left out.
    """
    out = {}
    for setting in SETTINGS:
        if setting.name in values:
            value = values[setting.name]
            out[setting.name] = (setting.from_parameter(value) if source == 'parameter'
                                 else setting.from_flag(value))
    return out
