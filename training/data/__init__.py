"""The training samples: their schema, the QA templates, and `dual-aeb data build`."""
