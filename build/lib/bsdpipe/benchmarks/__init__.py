"""Benchmarks behind ``bsdpipe bench NAME``: one module per benchmark, each defining
``register(sub)`` (adds its parser via ``bsdpipe.cli.command``) and returning a JSON-able
result with medians of several runs. Benchmarks are never timed unit tests."""
