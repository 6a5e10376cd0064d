"""robosuite's start-up log, filtered: imported before robosuite (envs/manipulation.py).

robosuite logs, at import, advice that concerns nothing here (no private macro file, and how to set
one up; robosuite_models and the mink IK missing, for robots these envs do not use), and an INFO
line for each controller config it loads. Those are dropped; its other warnings and errors pass.
"""

from __future__ import annotations

import logging

LOGGER = "robosuite_logs"  # robosuite.utils.log_utils' logger
ADVICE = ("No private macro file found", "It is recommended to use a private macro file", "To setup, run:",
          "Could not import robosuite_models", "Could not load the mink-based whole-body IK")


class StartupNoise(logging.Filter):
    def filter(self, record: logging.LogRecord) -> bool:
        return record.levelno >= logging.WARNING and not record.getMessage().startswith(ADVICE)


logging.getLogger(LOGGER).addFilter(StartupNoise())
