"""The rule service and the gateway import and build their apps without torch."""

from __future__ import annotations

import subprocess
import sys

BLOCK = """
import sys
class _Blocked:
    def find_spec(self, name, path=None, target=None):
        if name.split('.')[0] in ('torch', 'transformers', 'tokenizers', 'safetensors'):
            raise ImportError(f'{name} is blocked in this test')
        return None
sys.meta_path.insert(0, _Blocked())
"""


def _run(code: str) -> subprocess.CompletedProcess[str]:
    return subprocess.run([sys.executable, "-c", BLOCK + code], capture_output=True, text=True,
                          timeout=120)


def test_rule_service_needs_no_torch() -> None:
    result = _run("from services.rule_aeb.app import create_app; create_app(); "
                  "import cli.main; cli.main.build_parser(); print('ok')")
    assert result.returncode == 0, result.stderr
    assert result.stdout.strip().endswith("ok")


def test_gateway_needs_no_torch() -> None:
    result = _run("from gateway.app import create_app; create_app(); print('ok')")
    assert result.returncode == 0, result.stderr


def test_the_blocker_really_blocks() -> None:
    assert _run("import torch").returncode != 0
