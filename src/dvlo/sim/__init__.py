"""The LiDAR + camera simulator: KITTI odometry sequences from a procedural world (spec simulator.md).

Modules, one concept each:

- config.py      typed configuration and the presets urban | suburban | highway | tunnel | mixed
- trajectory.py  the road and the ego motion (kinematic bicycle model, or replay of a KITTI poses file)
- mesh.py        triangle batches with per-face material and object id
- world.py       the procedural world around the road; traffic.py the cars (parked and moving)
- textures.py    solid procedural textures and sun + ambient shading
- raycast.py     Embree ray casting (embreex, the library behind trimesh.ray.ray_pyembree)
- lidar.py       the HDL-64E model; camera.py image_2 with KITTI sequence 00's calibration
- render.py      one frame; extras.py the scene-flow extras; pipeline.py whole sequences in parallel
- preview.py     the contact sheet

Output: ROOT/sequences/XX/{velodyne,image_2,calib.txt,times.txt}, ROOT/poses/XX.txt and, with flow,
ROOT/extras/XX/{depth_2,flow_2,flow_occ_2,scene_flow,moving} (contract in dvlo.sim.extras):

- depth_2/NNNNNN.npy     float32 [H, W]: camera-z depth (m) at each image_2 pixel, 0 = sky (every frame)
- flow_2/NNNNNN.npy      float32 [H, W, 2]: optical flow (du, dv) px of image_2, frame i -> i+1
- flow_occ_2/NNNNNN.png  uint8 [H, W]: 255 = occluded or out of view in frame i+1 (or sky), else 0
- scene_flow/NNNNNN.npy  float32 [N, 3]: per point of velodyne/NNNNNN.bin, (position at i+1 in LiDAR frame
                         i+1) - (position at i in LiDAR frame i), noise-free; static: (T_{i+1}^-1 T_i - I) p
- moving/NNNNNN.npy      bool [N]: the point lies on a moving object

Flow extras exist for frames 0..n-2; depth_2 for every frame.
"""

from dvlo.sim.config import PRESETS, CameraConfig, LidarConfig, MotionConfig, SimConfig, WorldConfig
from dvlo.sim.pipeline import build_sequence, sequence_key, simulate, simulate_sequence

__all__ = [
    "PRESETS",
    "CameraConfig",
    "LidarConfig",
    "MotionConfig",
    "SimConfig",
    "WorldConfig",
    "build_sequence",
    "sequence_key",
    "simulate",
    "simulate_sequence",
]
