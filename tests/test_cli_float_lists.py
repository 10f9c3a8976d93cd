"""Option lists of numbers (CKIL's scale_grid) parse from the command line."""

import argparse
import dataclasses

import pytest

from ckil.algorithms.ckil import CKILConfig
from ckil.cli import _parse_field_value


def _field(name):
    return next(f for f in dataclasses.fields(CKILConfig) if f.name == name)


def test_float_list_parses():
    assert _parse_field_value(_field("scale_grid"))("1, 0.3,0.05") == (1.0, 0.3, 0.05)


def test_int_list_still_refuses_floats():
    with pytest.raises(argparse.ArgumentTypeError, match="integers"):
        _parse_field_value(_field("hidden"))("64,0.5")
