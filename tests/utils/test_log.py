"""The package's messages go through the 'gaussdet' logger (#25): progress lines are INFO
(silent in a library until logging is configured), warnings that change results are
WARNING (visible by default), and the command line shows both on stdout as before."""

import logging
import subprocess
import sys

from gaussdet.utils.log import Messages, cli_handler, logger


def test_library_default_info_silent_warning_visible():
    code = ("from gaussdet.utils.log import Messages; m = Messages(); "
            "m.info('group repair (level s): 17 -> 17 groups'); m.warning('dropped 3 bad boxes')")
    p = subprocess.run([sys.executable, "-c", code], capture_output=True, text=True, timeout=60)
    assert p.returncode == 0
    assert "group repair" not in p.stdout + p.stderr
    assert "dropped 3 bad boxes" in p.stderr


def test_redirect_and_silence():
    """An application adds its own handler (the CLI's, if installed, may stop propagation)."""
    got = []

    class Keep(logging.Handler):
        def emit(self, record):
            got.append((record.levelname, record.getMessage()))

    h, level = Keep(), logger.level
    logger.addHandler(h)
    logger.setLevel(logging.INFO)
    try:
        Messages().info("detecting labels with qwen on 3 views")
        Messages().warning("masks: simulated")
        logger.setLevel(logging.ERROR)  # silenced
        Messages().warning("not shown")
    finally:
        logger.removeHandler(h)
        logger.setLevel(level)
    assert got == [("INFO", "detecting labels with qwen on 3 views"), ("WARNING", "masks: simulated")]


def test_a_log_callable_gets_both_kinds():
    seen = []
    m = Messages(seen.append)
    m.info("a")
    m.warning("b")
    assert seen == ["a", "warning: b"]


def test_cli_handler_prints_like_the_cli_always_has(capsys):
    old = (list(logger.handlers), logger.level, logger.propagate)
    try:
        cli_handler()
        cli_handler()  # idempotent: one line per message
        Messages().info("group repair (level s): 17 -> 17 groups")
        Messages().warning("camera frame looks rotated")
        logger.warning("compiling the CPU renderer (first use, about 30 s)", extra={"notice": True})
        out = capsys.readouterr().out.splitlines()
        assert out == ["group repair (level s): 17 -> 17 groups", "warning: camera frame looks rotated",
                       "compiling the CPU renderer (first use, about 30 s)"]
    finally:
        logger.handlers[:], logger.level, logger.propagate = old[0], old[1], old[2]
