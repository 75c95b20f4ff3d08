"""Bench data: the generator of docs/method.md §2 and the shipped data set (``bench_data.csv``)."""

from __future__ import annotations

from .bench import (
    CSV_COLUMNS,
    DEFAULT_BENCH_CSV,
    DOF_NAMES,
    REALISTIC_BENCH_CSV,
    BenchData,
    generate_bench_data,
    hysteresis,
    hysteresis_width,
    load_bench_data,
    motor_angles,
    motor_sweeps,
    play_output,
    realistic_bench_config,
    single_motor_segment,
    tip_envelope,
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
    "REALISTIC_BENCH_CSV",
    "motor_angles",
    "play_output",
    "realistic_bench_config",
    "single_motor_segment",
    "tip_envelope",
]
