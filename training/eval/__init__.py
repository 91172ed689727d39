"""Open-loop evaluation (`dual-aeb eval`): the paper's braking and text metrics.

    metrics.py      pure metric functions (precision/recall, confusion, AP, ECE, BLEU-4,
                    METEOR, ROUGE-L)
    predictions.py  the predictions file format (pydantic), loading and validation
    score.py        one method's report block from samples + predictions
    predict.py      runs a model directory on samples as the MLLM service does
    baselines.py    rule AEB alone, always-normal, the frame-only classifier
    report.py       report.json, report.md and the plots
    wordnet.py      WordNet for METEOR from Debian's packages (offline)
    cli.py          the command

Importing this package loads nothing heavy (no torch, nltk or matplotlib); see docs/eval.md.
"""
