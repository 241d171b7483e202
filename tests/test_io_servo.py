"""Servo log reader: the t, goal_deg, present_deg CSV and its bad inputs."""

from __future__ import annotations

import numpy as np
import pytest

from tipsense.errors import InputError
from tipsense.io.servo import read_servo


def write(tmp_path, text, name="servo.csv"):
    p = tmp_path / name
    p.write_text(text)
    return p


def test_reads_columns_in_any_order_with_extra(tmp_path):
    df = read_servo(write(tmp_path, "present_deg, t, goal_deg, load\n0.5,0.0,1.0,3\n1.5,0.02,2.0,3\r\n"))
    assert list(df.columns) == ["t", "goal_deg", "present_deg"]
    np.testing.assert_allclose(df.to_numpy(), [[0.0, 1.0, 0.5], [0.02, 2.0, 1.5]])


def test_missing_column(tmp_path):
    with pytest.raises(InputError, match=r"servo\.csv:1: missing column\(s\) present_deg"):
        read_servo(write(tmp_path, "t,goal_deg\n0,1\n"))


def test_non_monotonic_t(tmp_path):
    with pytest.raises(InputError, match=r"servo\.csv:4:1: t not increasing \(0\.2 then 0\.1 s\)"):
        read_servo(write(tmp_path, "t,goal_deg,present_deg\n0,1,1\n0.2,1,1\n0.1,1,1\n"))


@pytest.mark.parametrize("value", ["abc", "", "inf", "nan"])
def test_non_numeric(tmp_path, value):
    with pytest.raises(InputError, match=r"servo\.csv:3:3: present_deg: not a finite number"):
        read_servo(write(tmp_path, f"t,goal_deg,present_deg\n0,1,1\n0.1,1,{value}\n0.2,1,1\n"))


def test_empty_and_missing(tmp_path):
    with pytest.raises(InputError, match="no rows"):
        read_servo(write(tmp_path, "t,goal_deg,present_deg\n"))
    with pytest.raises(InputError, match="not a servo CSV"):
        read_servo(write(tmp_path, ""))
    with pytest.raises(InputError, match="not found"):
        read_servo(tmp_path / "nope.csv")
