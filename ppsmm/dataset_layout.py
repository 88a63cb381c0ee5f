"""How ppsmm's sensors are named and declared in a LeRobotDataset: the one place that maps `modality/name` keys to
lerobot feature names and back, and that knows the previous layout.

Layout 2 (current) follows lerobot's conventions (`lerobot.utils.constants`):
    rgb/<camera>        -> observation.images.<camera>   (dtype "image": lerobot's `meta.camera_keys`)
    state/ee            -> observation.state             (the robot state lerobot's policies read)
    <modality>/<name>   -> observation.<modality>.<name> (e.g. observation.audio.mics, observation.pointcloud.front,
                                                          observation.state.<name> for another state sensor)
Layout 1 (previous) named every sensor `observation.<modality>.<name>`, so lerobot found neither its cameras by
name nor its robot state; ppsmm still reads it (the sidecar maps its names), `ppsmm convert` rewrites it.

What lerobot 0.4.4 makes of the other sensors: `datasets.utils.dataset_to_policy_features` types a feature VISUAL
when its dtype is "image"/"video", ENV when it is named exactly `observation.environment_state`, and STATE when its
name merely starts with "observation" -- whatever its shape. So the (2, 3200) float32 audio and the (N, 3) cloud are
STATE features to lerobot, and only a name outside `observation.` would avoid that (lerobot would then drop them from
every policy's inputs). That costs nothing: lerobot's policies read the robot state only from the exact key
`observation.state` (`PreTrainedConfig.robot_state_feature`), so ACT, diffusion and pi0 leave the audio and the
cloud alone apart from normalising them element-wise with their (2, 3200) / (N, 3) stats. They keep the clear name.
"""
from __future__ import annotations

from typing import Any

import numpy as np

from ppsmm.specs import SensorSpec, SpecError

LAYOUT_VERSION = 2
"""the sidecar `version` of a dataset written with the names below."""
PREVIOUS_LAYOUTS = (1,)
ACTION = "action"
OBSERVATION = "observation"
IMAGES = "observation.images"
ROBOT_STATE_KEY = "state/ee"
ROBOT_STATE = "observation.state"
RESERVED_MODALITIES = ("images", "environment_state")
"""modalities whose plain `observation.<modality>.<name>` would collide with lerobot's image or env-state keys."""
BASE_MODALITIES = ("rgb", "state")
"""what a base may read: cameras and robot state. Every other sensor (audio, point cloud, a plugin's) is one the
proxies are meant to add (paper Sec. 3: the base is RGB-only), so a base trained on it could already see it."""


def beyond_base(keys) -> list[str]:
    """The sensor keys among `keys` that a base must not read (modality not in `BASE_MODALITIES`), in order."""
    return [key for key in keys if _split(key)[0] not in BASE_MODALITIES]


def _split(key: str) -> tuple[str, str]:
    modality, slash, name = key.partition("/")
    if not slash or not modality or not name or "/" in name or "." in modality:
        raise SpecError(f"observation key {key!r} must look like 'modality/name' (one '/', no '.' in the "
                        "modality)")
    if modality in RESERVED_MODALITIES:
        raise SpecError(f"observation key {key!r}: modality {modality!r} is reserved by lerobot's naming; "
                        f"use another (cameras are 'rgb/<camera>')")
    return modality, name


def feature_name(key: str) -> str:
    """The lerobot feature name of a sensor key: `"rgb/front" -> "observation.images.front"`."""
    modality, name = _split(key)
    if modality == "rgb":
        return f"{IMAGES}.{name}"
    if key == ROBOT_STATE_KEY:
        return ROBOT_STATE
    return f"{OBSERVATION}.{modality}.{name}"


def sensor_key(feature: str) -> str:
    """The inverse of `feature_name`: `"observation.images.front" -> "rgb/front"`."""
    if feature == ROBOT_STATE:
        return ROBOT_STATE_KEY
    if feature.startswith(IMAGES + "."):
        return "rgb/" + feature[len(IMAGES) + 1:]
    prefix, _, rest = feature.partition(".")
    modality, _, name = rest.partition(".")
    if prefix != OBSERVATION or not modality or not name or modality in RESERVED_MODALITIES:
        raise SpecError(f"feature {feature!r} is not a ppsmm sensor name; expected 'observation.images.<camera>', "
                        f"'{ROBOT_STATE}' or 'observation.<modality>.<name>'")
    key = f"{modality}/{name}"
    if feature_name(key) != feature:
        raise SpecError(f"feature {feature!r} is not a ppsmm sensor name; {key!r} is stored as "
                        f"{feature_name(key)!r}")
    return key


def previous_feature_name(key: str) -> str:
    """The layout-1 name of a sensor key: `"rgb/front" -> "observation.rgb.front"`."""
    modality, name = _split(key)
    return f"{OBSERVATION}.{modality}.{name}"


def is_image(spec: SensorSpec) -> bool:
    return spec.dtype == "uint8" and len(spec.shape) == 3 and spec.shape[-1] == 3


def lerobot_features(sensor_specs: dict[str, SensorSpec], action_dim: int) -> dict[str, dict[str, Any]]:
    """The lerobot `features` dict of a task: cameras as `image` features, every other sensor a numeric array.

    Raises:
        SpecError: a camera (`rgb/...`) that is not uint8 (H, W, 3), or a non-numeric sensor.
    """
    features: dict[str, dict[str, Any]] = {}
    for key, spec in sensor_specs.items():
        if np.dtype(spec.dtype).kind not in "biuf":
            raise SpecError(f"sensor {key!r}: dtype must be numeric to store it, got {spec.dtype!r}")
        if spec.modality == "rgb" and not is_image(spec):
            raise SpecError(f"sensor {key!r}: a camera is stored as a lerobot image and must be uint8 (H, W, 3), "
                            f"got {spec.dtype} {spec.shape}")
        if spec.modality == "rgb":
            features[feature_name(key)] = {"dtype": "image", "shape": spec.shape,
                                           "names": ["height", "width", "channels"]}
        else:
            features[feature_name(key)] = {"dtype": spec.dtype, "shape": spec.shape, "names": None}
    features[ACTION] = {"dtype": "float32", "shape": (action_dim,), "names": None}
    return features


def check_sidecar_names(features: dict[str, str], version: int, where: str) -> None:
    """Raise ValueError unless a sidecar's `features` map (lerobot name -> sensor key) names every sensor as
    layout `version` does."""
    name_of = feature_name if version == LAYOUT_VERSION else previous_feature_name
    for feature, key in features.items():
        if feature != name_of(key):
            raise ValueError(f"damaged dataset: {where} maps feature {feature!r} to {key!r}; layout {version} "
                             f"names it {name_of(key)!r}")
