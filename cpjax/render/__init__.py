"""Point-cloud virtual views, RVT-2 style, in pure jitted JAX (DESIGN.md, "Point-cloud views").

Data flow for one sample (vmap over a batch):

    cloud = fuse(rgb, depth, K, cam2world)              # world metres, cropped to the bounds
    pts = normalise(cloud.xyz)                          # cube frame [-1, 1]^3
    cams = static_cameras(224)                          # top, front, right (orthographic)
    views = render_views(cams, pts, cloud.rgb, cloud.valid)          # [3, 224, 224, 10]
    point, score = heatmaps_to_point(cams, heatmaps)    # stage-1 translation, cube frame
    zcams, zviews = zoomed_views(cams, pts, cloud.rgb, cloud.valid, point)   # stage 2, x4
    dcam, dview = dynamic_view(pts, cloud.rgb, cloud.valid, wrist_cam2world)  # egocentric
    targets = heatmap_targets(cams, normalise(gt_translation))       # [3, 224, 224]

Frames: world metres (cloud.py) vs the normalised cube; cameras, renders and heatmaps use the
cube. Pixels: (column, row) with centres at integers.
"""

from cpjax.render.augment import Augmented, augment, fold_yaw, move_pose, quat_to_euler_bins, yaw_shift_transform
from cpjax.render.cameras import (
    DEFAULT_SIZE,
    STATIC_VIEWS,
    VirtualCamera,
    camera_at,
    dynamic_camera,
    pinhole_camera,
    project,
    stack_cameras,
    static_cameras,
    unproject,
    visible,
    zoom,
)
from cpjax.render.cloud import (
    SCENE_BOUNDS,
    Cloud,
    crop,
    cube_frame,
    denormalise,
    fuse,
    in_bounds,
    is_empty,
    normalise,
    to_cube,
)
from cpjax.render.heatmap import (
    SIGMA,
    PointSearch,
    bilinear,
    brute_force_search,
    candidate_grid,
    heatmap_targets,
    heatmaps_to_point,
    project_point,
    search,
)
from cpjax.render.keypoints import KeypointConfig, Keypoints
from cpjax.render.views import CHANNELS, NUM_CHANNELS, Views, dynamic_view, pixel_location, render_views, static_views, zoomed_views
from cpjax.render.zbuffer import BG_DEPTH, BG_FEAT, kernel_offsets, render, splat

__all__ = [
    "Augmented", "augment", "fold_yaw", "move_pose", "quat_to_euler_bins", "yaw_shift_transform",
    "DEFAULT_SIZE", "STATIC_VIEWS", "VirtualCamera", "camera_at", "dynamic_camera", "pinhole_camera", "project",
    "stack_cameras", "static_cameras", "unproject", "visible", "zoom",
    "SCENE_BOUNDS", "Cloud", "crop", "cube_frame", "denormalise", "fuse", "in_bounds", "is_empty", "normalise",
    "to_cube",
    "SIGMA", "PointSearch", "bilinear", "brute_force_search", "candidate_grid", "heatmap_targets",
    "heatmaps_to_point", "project_point", "search",
    "KeypointConfig", "Keypoints",
    "CHANNELS", "NUM_CHANNELS", "Views", "dynamic_view", "pixel_location", "render_views", "static_views",
    "zoomed_views",
    "BG_DEPTH", "BG_FEAT", "kernel_offsets", "render", "splat",
]
