"""The paper's published numbers (Tables 1–3), to print beside a reproduction's.

Rows are :data:`hmp.evaluation.metrics.TABLE_ROWS` less ``timeout``, which the paper does not report.
"""

from __future__ import annotations

from hmp.evaluation.metrics import TABLE_ROWS

ROWS = tuple(row for row in TABLE_ROWS if row != "timeout")
"""The order of every tuple below."""

TABLE_1 = {  # 1 000 test episodes, 12 agents per spawn
    "sarl": (0.524, 0.289, 0.05, 0.155, 0.022, 0.062, 78.36, 0.154, 0.144, 0.153, 0.045),
    "eb-cadrl": (0.649, 0.128, 0.019, 0.047, 0.015, 0.047, 93.42, 0.147, 0.181, 0.184, 0.4525),
    "hmp-drl": (0.836, 0.123, 0.019, 0.044, 0.004, 0.056, 72.03, 0.166, 0.183, 0.209, 0.685),
}
TABLE_2 = {  # the same networks, 3 agents per spawn
    "sarl": (0.719, 0.054, 0.009, 0.018, 0.004, 0.023, 89.72, 0.15, 0.151, 0.157, 0.6465),
    "eb-cadrl": (0.712, 0.034, 0.003, 0.015, 0.0, 0.016, 98.89, 0.166, 0.169, 0.249, 0.671),
    "hmp-drl": (0.936, 0.017, 0.001, 0.007, 0.0, 0.009, 72.84, 0.182, 0.15, 0.208, 0.9165),
}
TABLE_3_WITHOUT_CHECKPOINT_REWARD = (0.615, 0.13, 0.018, 0.054, 0.008, 0.05, 79.59, 0.153, 0.182, 0.2, 0.432)
"""HMP-DRL trained with R_cp = 0 (Table 3); with R_cp = 0.3 it is Table 1's HMP-DRL."""

PAPER_TEST_EPISODES = 1000
"""The paper's test split: every number above is over it."""
PAPER_TABLES = {12: TABLE_1, 3: TABLE_2}
"""By agents per spawn."""


def paper_value(agents: int, network: str, row: str) -> float | None:
    """The paper's number for a network (``hmp-drl-no-r-cp``: the ablation) and row, if it has one."""
    if network == "hmp-drl-no-r-cp":
        values = TABLE_3_WITHOUT_CHECKPOINT_REWARD if agents == 12 else None
    else:
        values = PAPER_TABLES.get(agents, {}).get(network)
    return None if values is None or row not in ROWS else values[ROWS.index(row)]
