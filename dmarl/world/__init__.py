"""The simulated world: textured boxes on a textured ground, viewpoint poses, a numpy ray caster.

- ``textures``: non-repeating textures cut from the photos bundled with scikit-image.
- ``scene``: ``build_scene(cfg) -> Scene`` (boxes, object faces, true surface for scoring).
- ``viewpoints``: the grid of camera poses in front of each face, jitter, corner views.
- ``render``: ``Renderer`` (pinhole ray caster, COLMAP pixel convention).
- ``viewcache``: ``ViewCache``, every view rendered, described and encoded once.
- ``store``: ``ViewStore``, the on-disk cache behind it (``dmarl cache info|clear``).

See docs/world.md. Imports: numpy, skimage.data (photos), dmarl.config, dmarl.core.geometry,
dmarl.errors, dmarl.features (viewcache).
"""

from dmarl.world.render import RayHits, Renderer, pixel_rays, project_points
from dmarl.world.scene import FaceFrame, Scene, build_scene
from dmarl.world.store import ViewStore
from dmarl.world.textures import SceneTextures, Texture, available_photos, build_textures
from dmarl.world.viewcache import Shot, ViewCache
from dmarl.world.viewpoints import (
    all_viewpoints,
    corner_transition_poses,
    grid_center_altitude,
    jittered_pose,
    viewpoint_pose,
)

__all__ = [
    "FaceFrame",
    "RayHits",
    "Renderer",
    "Scene",
    "SceneTextures",
    "Shot",
    "Texture",
    "ViewCache",
    "ViewStore",
    "all_viewpoints",
    "available_photos",
    "build_scene",
    "build_textures",
    "corner_transition_poses",
    "grid_center_altitude",
    "jittered_pose",
    "pixel_rays",
    "project_points",
    "viewpoint_pose",
]
