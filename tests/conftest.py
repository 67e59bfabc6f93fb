"""Test-session settings shared by every test file.

The fast engine builds its ahead-of-time kernels in a detached background process after a run
(``PALS_ENGINE_AOT``); in the suite that would leave compile jobs running beside the tests, so it
is off here, for this process and every command a test starts. The tests of the build itself
set ``PALS_ENGINE_AOT=sync`` with monkeypatch.
"""

import os

os.environ["PALS_ENGINE_AOT"] = "0"
