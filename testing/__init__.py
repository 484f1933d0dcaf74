"""occdiff.testing: servers for tests, the demo, the paper's experiments and the benchmarks: a real
``occdiff serve`` in a child process (``process``) or in a thread of this process (``inprocess``),
untrained model folders (``models``), ``free_port`` and ``wait_for`` (``waiting``); small hand-made
cubes come from ``occdiff.testing.cubes`` (not imported here: it needs numpy). Importing it is light
(the server is imported when one starts)."""

from occdiff.testing.inprocess import InProcessServer
from occdiff.testing.models import save_untrained_model
from occdiff.testing.process import (
    TestServer,
    free_port,
    no_start_delay,
    no_start_delay_file,
    start_test_server,
)
from occdiff.testing.waiting import wait_for

__all__ = ["InProcessServer", "TestServer", "free_port", "no_start_delay", "no_start_delay_file", "save_untrained_model",
           "start_test_server", "wait_for"]
