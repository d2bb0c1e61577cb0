"""Evaluation on a test split: baseline agents, PDMS tables, reward-learning diagnostics and reports."""

from idol_rl.evaluation.agents import (
    PDM_CLOSED,
    EgoStatusMLP,
    PlannerAgent,
    chosen_candidate,
    constant_velocity,
    evaluate_agents,
    format_table,
    human_log,
    mean_scores,
    planner_agent,
    scene_batches,
    score_scenes,
    train_ego_mlp,
    write_report,
)
from idol_rl.evaluation.diagnostics import (
    Evaluation,
    auc,
    average_ranks,
    brier,
    diagnose,
    head_diagnostics,
    planner_diagnostics,
    selection_diagnostics,
    spearman,
)

__all__ = [
    "PDM_CLOSED", "EgoStatusMLP", "Evaluation", "PlannerAgent", "auc", "average_ranks", "brier", "chosen_candidate", "constant_velocity", "diagnose",
    "evaluate_agents", "format_table", "head_diagnostics", "human_log", "mean_scores", "planner_agent", "planner_diagnostics",
    "scene_batches", "score_scenes", "selection_diagnostics", "spearman", "train_ego_mlp", "write_report",
]
