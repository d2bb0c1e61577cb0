"""Evaluation on a test split: baseline agents, PDMS tables and reports."""

from idol_rl.evaluation.agents import (
    PDM_CLOSED,
    EgoStatusMLP,
    constant_velocity,
    evaluate_agents,
    format_table,
    human_log,
    planner_agent,
    train_ego_mlp,
    write_report,
)

__all__ = [
    "PDM_CLOSED", "EgoStatusMLP", "constant_velocity", "evaluate_agents", "format_table", "human_log", "planner_agent",
    "train_ego_mlp", "write_report",
]
