"""Converters from the paper's real datasets (Bench2Drive, MM-AU) to training samples.

`bench2drive` and `mm_au` read each dataset in its published on-disk layout and make
`Draft`s (everything of a sample but the decision round's AEB-Prompt); `common` gives half of
them a wrong initial decision, writes the samples, the frames, the split and the manifest;
`cli` is `dual-aeb data convert`. See docs/convert.md.
"""
