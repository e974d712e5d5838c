"""
Property tests (hypothesis) of ContractingVectorField.fit on random and degenerate input.

Whatever it is given, fit either returns a field that is finite at its own demonstrations or
raises a clear error: ValueError or TypeError with a message, or the library's SolverError.
"""

from cvf_ros.learning.cone_program import SolverError
from cvf_ros.learning.demonstrations import Demonstration
from cvf_ros.learning.field import ContractingVectorField
from hypothesis import given, HealthCheck, settings, strategies as st
from hypothesis.extra.numpy import arrays as np_arrays
import numpy as np

# Fixed small settings: these tests are about input handling, not about model selection.
QUICK = {'kernel': 'curl_free', 'n_features': 20, 'bandwidth': 0.5, 'regularization': 1e-3,
         'n_contraction_points': 20, 'seed': 0, 'max_iters': 2000}
FUZZ = settings(max_examples=150, deadline=None, database=None,
                suppress_health_check=[HealthCheck.too_slow, HealthCheck.data_too_large])
CLEAR = (ValueError, TypeError, SolverError)
# A clear message names what is wrong in the user's terms (not numpy's or the solver's).
SUBJECTS = ('demonstration', 'goal', 'nothing to learn', 'status')

any_float = st.floats(allow_nan=True, allow_infinity=True)
scaled = st.sampled_from([1e-150, 1e-9, 1e-3, 1.0, 1e3, 1e9, 1e150])


@st.composite
def demonstration(draw, n_dims):
    """Draw a demonstration that is sometimes fine and often broken in one or more ways."""
    n = draw(st.one_of(st.integers(0, 4), *[st.integers(3, 25)] * 4))
    kind = draw(st.sampled_from(['smooth', 'smooth', 'random', 'random', 'constant',
                                 'collinear', 'any']))
    scale = draw(scaled)
    t = np.linspace(0.0, draw(st.sampled_from([1e-9, 1e-3, 1.0, 1e4])), n)
    if kind == 'smooth':
        start = np.array(draw(st.lists(st.floats(-1, 1), min_size=n_dims, max_size=n_dims)))
        positions = scale * np.outer(np.exp(-3 * t / max(t[-1] if n else 1.0, 1e-300)), start)
    elif kind == 'random':
        positions = scale * draw(np_arrays(np.float64, (n, n_dims),
                                           elements=st.floats(-1, 1)))
    elif kind == 'constant':
        positions = np.full((n, n_dims), scale)
    elif kind == 'collinear':
        positions = scale * np.outer(np.linspace(1, 0, n), np.ones(n_dims))
    else:
        positions = draw(np_arrays(np.float64, (n, n_dims), elements=any_float))
    times_kind = draw(st.sampled_from(
        ['good'] * 6 + ['duplicate', 'backward', 'any', 'short', 'shifted', 'shifted']))
    if times_kind == 'duplicate' and n > 1:
        t[1] = t[0]
    elif times_kind == 'backward':
        t = t[::-1].copy()
    elif times_kind == 'any':
        t = draw(np_arrays(np.float64, (n,), elements=any_float))
    elif times_kind == 'short':
        t = t[:max(n - 1, 0)]
    elif times_kind == 'shifted':
        t = t + draw(st.sampled_from([-1e9, 1e9, 1.7e9]))
    if draw(st.integers(0, 19)) == 0 and n:
        positions[draw(st.integers(0, n - 1))] = draw(st.sampled_from([np.nan, np.inf]))
    if draw(st.booleans()):
        return Demonstration(positions, t, name='fuzz')
    return (positions, t)


@st.composite
def demonstration_lists(draw):
    n_dims = draw(st.integers(1, 3))
    demos = [draw(demonstration(n_dims)) for _ in range(draw(st.integers(0, 4)))]
    if demos and draw(st.integers(0, 7)) == 0:   # one of another dimension
        demos.append(draw(demonstration(n_dims % 3 + 1)))
    return demos


def check_fit(demos, goal=None, **settings_):
    options = dict(QUICK, **settings_)
    try:
        field = ContractingVectorField(**options).fit(demos, goal=goal)
    except CLEAR as error:
        assert any(word in str(error) for word in SUBJECTS), (
            f'unclear {type(error).__name__}: {error}')
        return None
    for demo in demos:
        positions = demo.positions if isinstance(demo, Demonstration) else demo[0]
        values = field(np.asarray(positions, dtype=float).reshape(-1, field.n_dims_))
        assert np.isfinite(values).all(), 'fit returned a field that is not finite on its data'
    return field


@FUZZ
@given(demos=demonstration_lists())
def test_fit_random_and_degenerate_demonstrations(demos):
    check_fit(demos)


# Goals up to 1e30 from the data; farther ones are the known failure below.
goal_values = st.one_of(st.floats(-1e30, 1e30), st.sampled_from([np.nan, np.inf, -np.inf]))


@FUZZ
@given(goal=st.one_of(st.none(), st.lists(goal_values, min_size=0, max_size=4),
                      st.text(max_size=3), st.just([[1.0, 2.0]])),
       kernel=st.sampled_from(['curl_free', 'gaussian_separable']))
def test_fit_with_odd_goals(goal, kernel):
    t = np.linspace(0.0, 1.0, 30)
    demos = [(np.outer(1 - t, [0.5, 0.2]) + 0.01 * k, t) for k in range(2)]
    check_fit(demos, goal=goal, kernel=kernel)


def test_fit_with_a_goal_absurdly_far_from_the_data():
    # Was "ScsWork allocation error!"; now refused before any solve, naming the goal.
    t = np.linspace(0.0, 1.0, 30)
    demos = [(np.outer(1 - t, [0.5, 0.2]) + 0.01 * k, t) for k in range(2)]
    check_fit(demos, goal=[0.0, 1e90])


@settings(max_examples=15, deadline=None, database=None)
@given(demos=demonstration_lists())
def test_fit_with_settings_chosen_from_the_data(demos):
    """The selection path (kernel, bandwidth, lambda chosen) must also fail cleanly."""
    check_fit(demos, kernel='auto', bandwidth=None, regularization=None, n_features=20,
              n_contraction_points=20)


def test_not_a_list_of_demonstrations():
    for bad in (None, 3, 'abc', np.zeros((5, 2)), [None], [object()], [('a', 'b')],
                [(np.zeros((5, 2)), None)], [{'positions': 1}]):
        try:
            ContractingVectorField(**QUICK).fit(bad)
        except CLEAR as error:
            assert any(word in str(error) for word in SUBJECTS), error
        else:
            raise AssertionError(f'fit accepted {bad!r}')


def test_units_far_below_a_metre_are_fitted():
    # The "does not move away from the goal" test is relative: 1e-20-scale motions are fine.
    t = np.linspace(0.0, 1.0, 40)
    demos = [(np.outer(1 - t, [0.5, 0.2 + 0.05 * k]) * 1e-20, t) for k in range(2)]
    field = check_fit(demos)
    assert field is not None and np.linalg.norm(field(demos[0][0][0])) > 0


def test_too_few_features_for_the_equilibria_is_a_clear_error():
    t = np.linspace(0.0, 1.0, 40)
    demos = [(np.outer(1 - t, [0.5, 0.2]), t)]
    for kernel in ('curl_free', 'gaussian_separable'):
        try:
            ContractingVectorField(**dict(QUICK, kernel=kernel, n_features=1)).fit(demos)
        except ValueError as error:
            assert 'n_features' in str(error)
        else:
            raise AssertionError('one feature cannot vanish at the goal and still move')
