"""Candidate collectors (TorchRL BaseCollector; single-process, multi-process and on Ray), replay buffers of scored
candidates, and the metric cache (the anchor vocabulary's collected rows in a torchrl storage on disk)."""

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
from idol_rl.collectors.metric_cache import (
    MetricCacheError,
    build_metric_cache,
    default_cache_dir,
    load_metric_cache,
    metric_cache_storage,
)
from idol_rl.collectors.multi import MultiCandidateCollector

__all__ = [
    "CANDIDATES_KEY", "INDEX_KEY", "PRIORITY_KEY", "SAMPLES_KEY", "SAMPLE_CANDIDATE_KEY", "SAMPLE_LOG_PROB_KEY", "AnchorVocabularyPolicy", "CandidateCollector", "MetricCacheError",
    "MultiCandidateCollector", "PlannerCandidatePolicy", "RayCandidateCollector", "build_metric_cache", "default_cache_dir", "load_metric_cache",
    "make_replay_buffer", "metric_cache_storage", "nearest_candidate", "reward_head_error", "weights_state_dict",
]
