"""Bench data: the generator of SPEC §2 and the shipped data set (``bench_data.csv``)."""

from __future__ import annotations

from .bench import (
    CSV_COLUMNS,
    DEFAULT_BENCH_CSV,
    DOF_NAMES,
    BenchData,
    generate_bench_data,
    hysteresis,
    hysteresis_width,
    load_bench_data,
    motor_sweeps,
)

__all__ = [
    "BenchData",
    "CSV_COLUMNS",
    "DEFAULT_BENCH_CSV",
    "DOF_NAMES",
    "generate_bench_data",
    "hysteresis",
    "hysteresis_width",
    "load_bench_data",
    "motor_sweeps",
]
