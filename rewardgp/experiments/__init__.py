"""The three experiment protocols (active reward learning, tabular IRL, continuous IOC).

Each is a frozen configuration dataclass and a ``run(...)`` returning a typed result; the
trainers nest these configurations and call ``run``; benchmarks and notebooks call them too.
"""
