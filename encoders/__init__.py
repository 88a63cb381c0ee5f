"""Built-in sensor encoders. Importing this package registers them in `ppsmm.registry.ENCODERS`:

`rgb` (GroupNorm conv net, pooled or spatial tokens), `pointcloud` (DP3 PointNet), `pointcloud-groups` (a token per
farthest-point region of the cloud, PointNet++ set abstraction), `pointcloud-bev` (a conv net over the cloud's
bird's-eye height map, spatial-softmax keypoints), `pointcloud-peaks` (the same map, a token per detected
object and one for the cup), `audio` (log-mel + conv net, optional inter-mic
level difference), `state` (MLP), `text` (frozen MiniLM, list of strings in).
"""
from encoders import audio, pointcloud, pointcloud_bev, pointcloud_groups, pointcloud_peaks, rgb, state, text
from encoders.audio import AudioEncoder, log_mel, mel_spectrogram
from encoders.pointcloud import PointCloudEncoder
from encoders.pointcloud_bev import HeightMapPointCloudEncoder
from encoders.pointcloud_groups import GroupedPointCloudEncoder
from encoders.pointcloud_peaks import PeakTokenPointCloudEncoder
from encoders.rgb import RGBEncoder
from encoders.state import StateEncoder
from encoders.text import TextEncoder

__all__ = ["AudioEncoder", "GroupedPointCloudEncoder", "HeightMapPointCloudEncoder", "PeakTokenPointCloudEncoder",
           "PointCloudEncoder", "RGBEncoder",
           "StateEncoder", "TextEncoder", "audio", "log_mel", "mel_spectrogram", "pointcloud", "pointcloud_bev",
           "pointcloud_groups", "pointcloud_peaks", "rgb", "state", "text"]
