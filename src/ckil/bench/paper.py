"""The CKIL paper's published numbers; docs/paper_numbers.md lists them with their provenance.

Figure values were read off the published plots by eye: treat them as +-10 (CartPole,
LunarLander) and +-5 (Acrobot). Table 2 is printed in the paper (mean +- std of return).
They are used only to print "paper" and "difference" columns beside our own results.
"""

from __future__ import annotations

__all__ = [
    "FIGURE1",
    "LEVELS",
    "READ_OFF",
    "TABLE2",
    "TABLE2_ENV",
    "TABLE2_VARIANT",
    "paper_column",
]

_COLS = ("CKIL", "BC", "IQ-Learn", "EDM", "RCAL", "VDICE", "AVRIL", "DSFN")


def _table(rows: dict[int, tuple[float, ...]]) -> dict[str, dict[int, float]]:
    return {c: {tau: vals[i] for tau, vals in rows.items()} for i, c in enumerate(_COLS)}


FIGURE1: dict[str, dict[str, dict[int, float]]] = {
    "CartPole-v1": _table(
        {
            1: (455, 130, 420, 225, 125, 175, 375, 172),
            3: (500, 310, 460, 455, 300, 375, 430, 200),
            7: (500, 415, 500, 500, 450, 435, 425, 270),
            10: (500, 465, 500, 500, 480, 485, 425, 290),
            15: (500, 500, 500, 500, 500, 500, 500, 335),
        }
    ),
    "Acrobot-v1": _table(
        {
            1: (-82, -158, -85, -125, -295, -138, -295, -418),
            3: (-85, -95, -88, -88, -148, -105, -148, -360),
            7: (-85, -92, -88, -88, -98, -103, -98, -268),
            10: (-85, -90, -88, -88, -92, -98, -92, -228),
            15: (-85, -90, -88, -88, -90, -95, -90, -148),
        }
    ),
    # The paper used LunarLander-v2; Gymnasium 1.x calls the same task LunarLander-v3.
    "LunarLander-v3": _table(
        {
            1: (25, -35, 130, 5, -60, -250, -120, -270),
            3: (250, 180, 210, 185, 175, -175, 105, 55),
            7: (250, 230, 245, 235, 220, -155, 205, 110),
            10: (250, 240, 250, 240, 235, -150, 225, 190),
            15: (250, 245, 250, 245, 245, -150, 240, 210),
        }
    ),
}

READ_OFF = {"CartPole-v1": 10.0, "Acrobot-v1": 5.0, "LunarLander-v3": 10.0}

# (expert, random) reference levels of the paper's Figure 1.
LEVELS = {
    "CartPole-v1": (500.0, 22.0),
    "Acrobot-v1": (-85.0, -500.0),
    "LunarLander-v3": (270.0, -180.0),
}

# Table 2: LunarLander start shift, mean and std of return.
TABLE2_ENV = "LunarLander-v3"
TABLE2_VARIANT = "start_shift"
TABLE2: dict[str, dict[int, tuple[float, float]]] = {
    "EDM": {
        1: (-406.37, 340.03),
        3: (-299.21, 184.60),
        7: (-240.38, 202.53),
        10: (-38.36, 130.54),
        15: (89.32, 101.45),
    },
    "IQ-Learn": {
        1: (5.12, 190.12),
        3: (159.73, 120.18),
        7: (205.96, 99.68),
        10: (232.28, 87.66),
        15: (242.32, 77.59),
    },
    "CKIL": {
        1: (-0.81, 169.56),
        3: (202.73, 93.03),
        7: (239.78, 62.59),
        10: (245.41, 57.85),
        15: (247.40, 58.82),
    },
}

_ALIASES = {
    "ckil": "CKIL",
    "bc": "BC",
    "iqlearn": "IQ-Learn",
    "iq": "IQ-Learn",
    "edm": "EDM",
    "rcal": "RCAL",
    "vdice": "VDICE",
    "valuedice": "VDICE",
    "avril": "AVRIL",
    "dsfn": "DSFN",
}


def paper_column(algorithm: str) -> str | None:
    """The paper's column for a registry name (``iq_learn`` -> ``IQ-Learn``), or None."""
    return _ALIASES.get(algorithm.lower().replace("_", "").replace("-", ""))
