"""The kill of the resume tests, shared by test_reliability.py and test_sensitivity.py."""

import signal
import time


def kill_at_first_batch(p, first, timeout_s=600.0):
    """SIGKILL the process ``p`` as soon as the file ``first`` exists (its first saved batch); fails if
    ``p`` ends or ``timeout_s`` passes before that."""
    t0 = time.time()
    try:
        while not first.exists():
            assert p.poll() is None and time.time() - t0 < timeout_s, "no batch saved"
            time.sleep(0.01)
    finally:
        p.send_signal(signal.SIGKILL)
        p.communicate()
