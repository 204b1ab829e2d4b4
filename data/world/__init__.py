"""The procedural driving world: a deterministic town, its agents and ego, and the sensors that render it.

Everything comes from one simulated state per 20 Hz step (flat ground, upright boxes): a Manhattan town
(``town``), agents of the 10 classes (``agents``) moved by a car-following traffic model (``traffic``), the ego
on a turning route (``ego``), a 32-beam LiDAR (``lidar``) and 6 level pinhole cameras firing at the key frame's
time (``camera``), both ray-cast against the same geometry (``raycast``), and the ground truth (``ground_truth``).
A scene (``scene``) has key frames at 2 Hz, each with up to 10 past sweeps; ``cache`` stores scenes on disk and
``ProceduralDataset`` serves them as :class:`~unilion.data.schema.Sample` s::

    from unilion.data.world import ProceduralDataset, generate_scene
    samples = generate_scene(seed=0, num_frames=40)           # list[Sample]
    train = ProceduralDataset("cache/world", "train", num_scenes=100)
"""

from .scene import RenderedScene, SceneConfig, generate_scene, render_scene
from .source import ProceduralDataset

__all__ = ["ProceduralDataset", "RenderedScene", "SceneConfig", "generate_scene", "render_scene"]
