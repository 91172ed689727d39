"""The two AEB services: `rule_aeb` (quick path) and `mllm_aeb` (slow path)."""
