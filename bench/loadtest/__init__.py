"""`dual-aeb loadtest`: an open-loop load test of the gateway (docs/loadtest.md).

Pure core: `schedule` (streams and intended send times), `scenes` (per-stream scenes and
pre-rendered frames), `stats` (HdrHistogram latency per stream kind, answer counts),
`knee` (the most streams held within budget), `report` (JSON and Markdown). I/O shell:
`client` (sends each request at its intended time), `scrape` (the services' `/metrics`),
`procstat` (CPU and RSS from /proc), `stack` (starts the services), `plot`, `profile` (the
latency-profile proxy in front of the MLLM service) and `cli`.
"""
