# The embedded default world on highway-env (idol_rl.worlds.highway).
name: highway
families: null        # null = the split's family mix; or a list, e.g. [intersection, roundabout]
scene:                # idol_rl.worlds.highway.SceneConfig: array sizes and map crop
  max_objects: 32
  max_lane_segments: 256
  segment_points: 41
  point_spacing: 0.5
  max_areas: 24
  area_vertices: 64
  max_lights: 12
  route_points: 640
  route_behind: 30.0
  map_behind: 60.0
  map_ahead: 200.0
  map_side: 100.0
  warmup_s: 2.0
  hard_event_scale: 2.0
