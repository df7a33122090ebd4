"""Compatibility alias: this module moved to :mod:`isomitsuba.study.objectscene`.

``import isomitsuba.objectscene`` gives that module itself (one module object, so that a
variant change that reloads it is seen through both names).
"""

import importlib
import sys

sys.modules[__name__] = importlib.import_module("isomitsuba.study.objectscene")
