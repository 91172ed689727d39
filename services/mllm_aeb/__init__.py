"""The MLLM-powered AEB (the slow path): LLaVA-OneVision + `<AEB>` + a braking head, served.

Light to import: torch and transformers load only when a model is built or loaded.
"""
