"""The rule-based AEB (the quick path): a pure core and a thin FastAPI shell.

    from services.rule_aeb import RuleConfig, assess
    decision = assess(scene)              # proto.Scene -> proto.RuleDecision

Nothing here imports torch; the web shell lives in `app.py` and is not imported by `assess`.
"""

from .config import RuleConfig
from .decide import assess

__all__ = ["RuleConfig", "assess"]
