"""cvf and trainer_node run numpy's and scipy's BLAS on one thread unless told otherwise."""

import os
import subprocess
import sys

import pytest

PROBE = ('from cvf_ros.blas_threads import limit_blas_threads; '
         'from threadpoolctl import threadpool_info; '
         'applied = limit_blas_threads(); '
         'import numpy, scipy.linalg; '
         "print(applied, sorted({i['num_threads'] for i in threadpool_info() "
         "if i['user_api'] == 'blas' and 'scs' not in i['filepath']}))")


def probe(**env):
    clean = {k: v for k, v in os.environ.items()
             if k not in ('OPENBLAS_NUM_THREADS', 'OMP_NUM_THREADS', 'MKL_NUM_THREADS')}
    done = subprocess.run([sys.executable, '-c', PROBE], capture_output=True, text=True,
                          timeout=120, env=dict(clean, **env))
    assert done.returncode == 0, done.stderr
    return done.stdout.strip()


def test_one_thread_by_default():
    if len(os.sched_getaffinity(0)) < 2:
        pytest.skip('one CPU: BLAS starts with one thread anyway')
    assert probe() == 'True [1]'


def test_the_users_setting_wins():
    assert probe(OPENBLAS_NUM_THREADS='2') == 'False [2]'
