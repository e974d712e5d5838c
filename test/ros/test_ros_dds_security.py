"""
DDS security (SROS2) with the Fast DDS of the installed wheels: a keystore made with openssl.

The wheels' Fast DDS is built without the security plugins (docs/security.md), so a node asked
to enforce security must refuse to start rather than run unsecured: this test checks exactly
that, on a keystore that openssl verifies. If a later Fast DDS has the plugins, the node starts
and this test fails, saying so: then the enforcement test (a participant without the keystore's
permissions can neither publish a model nor read commands) becomes possible and is due.
"""

import os
import subprocess
import time

from geometry_msgs.msg import TwistStamped
import pytest
from ros_harness import REPO

pytestmark = pytest.mark.ros

MISSING = "This Fast DDS version doesn't have the security libraries"


def make_keystore(path: str, domain_id: int) -> None:
    subprocess.run(['bash', os.path.join(REPO, 'scripts', 'make_keystore.sh'), path,
                    str(domain_id)], check=True, capture_output=True)


def test_keystore_made_with_openssl_verifies(tmp_path):
    keystore = str(tmp_path / 'keystore')
    make_keystore(keystore, 7)
    ca = os.path.join(keystore, 'public', 'ca.cert.pem')
    for enclave in ('cvf_trainer', 'cvf_policy', 'cvf_sim'):
        directory = os.path.join(keystore, 'enclaves', enclave)
        subprocess.run(['openssl', 'verify', '-CAfile', ca, os.path.join(directory, 'cert.pem')],
                       check=True, capture_output=True)
        for signed in ('governance.p7s', 'permissions.p7s'):
            subprocess.run(['openssl', 'smime', '-verify', '-in', os.path.join(directory, signed),
                            '-CAfile', ca, '-out', os.devnull], check=True, capture_output=True)
        assert os.stat(os.path.join(directory, 'key.pem')).st_mode & 0o077 == 0
        with open(os.path.join(directory, 'permissions.xml')) as handle:
            permissions = handle.read()
        assert f'<subject_name>CN={enclave}</subject_name>' in permissions
        assert '<default>DENY</default>' in permissions
    with open(os.path.join(keystore, 'enclaves', 'cvf_policy', 'permissions.xml')) as handle:
        policy = handle.read()
    publish = policy.split('<publish>')[1].split('</publish>')[0]
    assert 'rt/cmd_vel' in publish and 'rt/model' not in publish   # it may only read models


def test_enforced_security_fails_closed_with_these_wheels(bed, tmp_path):
    keystore = str(tmp_path / 'keystore')
    make_keystore(keystore, bed.domain_id)
    commands = bed.collect(TwistStamped, 'cmd_vel')
    secure = {'ROS_SECURITY_KEYSTORE': keystore, 'ROS_SECURITY_ENABLE': 'true',
              'ROS_SECURITY_STRATEGY': 'Enforce'}
    policy = bed.start('policy_node', env=secure, ros_args=['--enclave', '/cvf_policy'])
    deadline = time.monotonic() + 30.0
    while policy.alive() and time.monotonic() < deadline and not commands:
        time.sleep(0.1)
    log = policy.output()
    print(log)
    if policy.alive() or commands:
        pytest.fail('the policy started with ROS_SECURITY_STRATEGY=Enforce: this Fast DDS has '
                    'the security plugins, so the enforcement test is now possible and due')
    assert policy.proc.returncode != 0
    assert MISSING in log and '-DSECURITY=ON' in log
    assert 'Found security directory: ' + os.path.join(keystore, 'enclaves', 'cvf_policy') in log
    assert not commands, 'it must not have commanded unsecured'
    bed.processes.remove(policy)
