"""Pictures of scenes, planner internals and runs (matplotlib, Agg, no display).

* :func:`explain_scenes` gathers what a scene's pictures show (:class:`SceneEvidence`);
* :func:`scene_bev`: the bird's-eye scene with the candidates, the chosen / oracle / human /
  PDM-Closed plans, their sub-metrics and the chosen plan's tracked ego boxes and events;
* :func:`inputs_panel`: the camera and LiDAR the planner saw, BEV semantics predicted vs
  target (current and future), the world model's latent changes and the IDM's spatial map
  per refinement iteration;
* :func:`training_curves` (a run's csv logs) and :func:`submetric_bars` (report.json);
* :func:`select_scenes`: scene indices by count, list, ``worst:N`` or ``regret:N``;
* :func:`drive_frame`: a light bird's-eye frame (map, objects, ego, plans) in a fixed window
  around the ego: the environments' ``rgb_array`` render;
* :func:`episode_animation`: a closed-loop episode (:class:`idol_rl.envs.DriveClosedLoopEnv`)
  as a GIF, one frame per plan while the traffic reacts;
* :func:`write_html_report`: report.html, the evaluation's tables, curves, sub-metric bars
  and a scene gallery in one self-contained page.

Each picture function returns a figure, or with ``path`` writes a PNG atomically and returns
the path, so a report can embed the figures or the files; :func:`figure_rgb` renders a
figure to an RGB array (for an HTML page, a logger or an animation).
"""

from idol_rl.viz.common import COLOURS, DPI, figure_rgb, png_bytes, save_figure, write_public
from idol_rl.viz.curves import read_losses, read_scalars, run_scalars, submetric_bars, training_curves
from idol_rl.viz.episode import Episode, episode_animation, planner_policy, record_episode, write_animation
from idol_rl.viz.events import step_events
from idol_rl.viz.evidence import PLAN_NAMES, PlanEvidence, SceneEvidence, explain_scenes
from idol_rl.viz.frame import drive_frame, drive_frame_rgb
from idol_rl.viz.internals import inputs_panel
from idol_rl.viz.report import HTMLReport, gallery_picks, markdown_html, write_html_report
from idol_rl.viz.scene import scene_bev
from idol_rl.viz.select import parse_scene_selector, select_scenes

__all__ = [
    "COLOURS", "DPI", "PLAN_NAMES", "Episode", "HTMLReport", "PlanEvidence", "SceneEvidence", "drive_frame",
    "drive_frame_rgb", "episode_animation", "explain_scenes", "figure_rgb", "gallery_picks", "inputs_panel",
    "markdown_html", "parse_scene_selector", "planner_policy", "png_bytes", "read_losses", "read_scalars", "record_episode",
    "run_scalars", "save_figure", "scene_bev", "select_scenes", "step_events", "submetric_bars", "training_curves",
    "write_animation", "write_html_report", "write_public",
]
