"""Candidate collectors (TorchRL BaseCollector; single-process, multi-process and on Ray) and replay buffers of scored candidates."""

from idol_rl.collectors.buffer import PRIORITY_KEY, make_replay_buffer, reward_head_error
from idol_rl.collectors.candidate import (
    CANDIDATES_KEY,
    INDEX_KEY,
    SAMPLE_CANDIDATE_KEY,
    SAMPLE_LOG_PROB_KEY,
    SAMPLES_KEY,
    AnchorVocabularyPolicy,
    CandidateCollector,
    PlannerCandidatePolicy,
    nearest_candidate,
    weights_state_dict,
)
from idol_rl.collectors.distributed import RayCandidateCollector
from idol_rl.collectors.multi import MultiCandidateCollector

__all__ = [
    "CANDIDATES_KEY", "INDEX_KEY", "PRIORITY_KEY", "SAMPLES_KEY", "SAMPLE_CANDIDATE_KEY", "SAMPLE_LOG_PROB_KEY", "AnchorVocabularyPolicy", "CandidateCollector", "MultiCandidateCollector",
    "PlannerCandidatePolicy", "RayCandidateCollector", "make_replay_buffer", "nearest_candidate", "reward_head_error", "weights_state_dict",
]
