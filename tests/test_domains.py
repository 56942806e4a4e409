"""Machine-wide ROS domain reservations (mfd_msgs_py.domains): no two live suites share a domain."""

import subprocess
import sys

import pytest

from mfd_msgs_py.domains import FIRST_ID, LAST_ID, reserve_domain_id

pytestmark = pytest.mark.process


def test_reservations_in_one_process_differ_and_come_back_when_released(tmp_path):
    a, b = reserve_domain_id(tmp_path), reserve_domain_id(tmp_path)
    assert a.domain_id != b.domain_id and FIRST_ID <= min(a.domain_id, b.domain_id) <= LAST_ID
    a.release()
    with reserve_domain_id(tmp_path) as c:  # the first free id from the same start: a's again
        assert c.domain_id == a.domain_id
    b.release()


def test_an_id_held_by_another_process_is_not_given_out(tmp_path):
    # the child takes the id this process would take first, and holds it until told to end
    child = subprocess.Popen(
        [sys.executable, "-c",
         "import sys; from mfd_msgs_py.domains import reserve_domain_id as r; "
         f"import os; os.getpid = lambda: {__import__('os').getpid()}; "
         f"x = r({str(tmp_path)!r}); print(x.domain_id, flush=True); sys.stdin.read()"],
        stdin=subprocess.PIPE, stdout=subprocess.PIPE, text=True)
    try:
        held = int(child.stdout.readline())
        with reserve_domain_id(tmp_path) as mine:
            assert mine.domain_id != held
    finally:
        child.communicate("", timeout=30)
    with reserve_domain_id(tmp_path) as again:  # the child ended: its lock went with it
        assert again.domain_id == held


def test_every_id_held_is_a_clear_error(tmp_path):
    held = [reserve_domain_id(tmp_path) for _ in range(LAST_ID - FIRST_ID + 1)]
    assert len({r.domain_id for r in held}) == LAST_ID - FIRST_ID + 1
    with pytest.raises(RuntimeError, match="all 200 ids 1..200 are held"):
        reserve_domain_id(tmp_path)
    for r in held:
        r.release()
