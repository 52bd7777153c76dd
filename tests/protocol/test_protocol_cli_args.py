"""The shared argparse number types."""

import argparse

import pytest

from vipose.protocol.cli_args import int_in, non_negative, positive


def test_positive_non_negative_int_in():
    assert positive(float)("2.5") == 2.5 and positive(int)("3") == 3
    assert non_negative(float)("0") == 0.0
    assert int_in(0, 65535)("65535") == 65535
    for conv, bad in ((positive(float), "0"), (positive(float), "inf"), (positive(float), "nan"),
                      (positive(int), "1.5"), (non_negative(float), "-1"),
                      (int_in(1, 100), "101"), (int_in(1, 100), "x")):
        with pytest.raises(argparse.ArgumentTypeError, match="expected"):
            conv(bad)


def test_argparse_reports_the_message():
    p = argparse.ArgumentParser()
    p.add_argument("--n", type=positive(int))
    with pytest.raises(SystemExit):
        p.parse_args(["--n", "0"])
    assert p.parse_args(["--n", "4"]).n == 4
