"""The three networks of SC-Depth and its Auto-Rectify extension, all over ResNet-18 encoders.

- ``DispResNet``: one image -> disparities at four scales, ``10 * sigmoid + 0.01`` (SC-Depth), so
  depth = 1 / disparity lies in (0.1, 100) in the network's (arbitrary, learnt) unit.
- ``PoseResNet``: a pair (camera 0, camera 1) -> 6-DoF pose ``(tx, ty, tz, rx, ry, rz)`` of camera 0
  in camera 1, ``X1 = R @ X0 + t`` (CONVENTIONS.md), Euler angles in radians, scaled by 0.01.
- ``RotationNet`` (ARN, Bian et al. TPAMI 2021): a pair -> the 3-DoF rotation ``(rx, ry, rz)`` of the
  same convention; the second frame warped by it is (nearly) a pure translation of the first. Its
  head is not scaled (sc_depth_pl's ``RotDecoder``), and it looks at the pair at half resolution.

All of them take images normalised by ``weakrect.train.data.normalize``. Their last layers (the
disparity heads, the pose and rotation regressions) run in fp32 also under bf16 autocast: a bf16
sigmoid rounds to exactly 1 (disparity 10.01) for inputs above about 6.2, where its gradient
vanishes, and quantises disparity to steps of 1/16 near 10; a bf16 mean over the head's cells keeps 8 bits.
"""

from __future__ import annotations

import torch
import torch.nn.functional as F
from torch import nn

from .resnet import ENCODER_CHANNELS, ResNet18Encoder, load_pretrained

DISP_ALPHA = 10.0
DISP_BETA = 0.01
POSE_SCALE = 0.01  # sc_depth_pl PoseDecoder: ``0.01 * out``
ROTATION_SCALE = 1.0  # sc_depth_pl RotDecoder: the mean of the last convolution, unscaled
DECODER_CHANNELS = (16, 32, 64, 128, 256)
NUM_SCALES = 4


def _fp32_region(like: torch.Tensor) -> torch.autocast:
    """Autocast off on ``like``'s device: what runs inside computes in the dtype it is given."""
    return torch.autocast(device_type=like.device.type, enabled=False)


class ConvBlock(nn.Module):
    """3x3 convolution with reflection padding and ELU (monodepth2's decoder block)."""

    def __init__(self, in_channels: int, out_channels: int, activate: bool = True):
        super().__init__()
        self.pad = nn.ReflectionPad2d(1)
        self.conv = nn.Conv2d(in_channels, out_channels, 3)
        self.act = nn.ELU(inplace=True) if activate else nn.Identity()

    def forward(self, x: torch.Tensor) -> torch.Tensor:
        return self.act(self.conv(self.pad(x)))


UPSAMPLE_MODES = ("nearest", "bilinear")
_ALIGN = {"nearest": {}, "bilinear": {"align_corners": False}}


class DepthDecoder(nn.Module):
    """U-Net decoder over the encoder's skips; a sigmoid head at each of scales 0-3.

    Each upsampling goes to the size of the next skip (scale 0: the input size) rather than by
    exactly 2, so inputs need not be multiples of 32; ``upsample`` is its interpolation: ``nearest``
    (SC-SfMLearner's DispResNet) or ``bilinear`` (sc_depth_pl's DepthNet, without corner alignment).
    """

    def __init__(self, upsample: str = "nearest"):
        super().__init__()
        if upsample not in UPSAMPLE_MODES:
            raise ValueError(f"upsample must be one of {UPSAMPLE_MODES}, not {upsample!r}")
        self.upsample = upsample
        enc, dec = ENCODER_CHANNELS, DECODER_CHANNELS
        self.upconv0 = nn.ModuleList()
        self.upconv1 = nn.ModuleList()
        for i in range(5):
            in0 = enc[-1] if i == 4 else dec[i + 1]
            self.upconv0.append(ConvBlock(in0, dec[i]))
            in1 = dec[i] + (enc[i - 1] if i > 0 else 0)
            self.upconv1.append(ConvBlock(in1, dec[i]))
        self.dispconv = nn.ModuleList(ConvBlock(dec[s], 1, activate=False) for s in range(NUM_SCALES))

    def forward(self, features: list[torch.Tensor], size: tuple[int, int]) -> list[torch.Tensor]:
        x = features[-1]
        out: list[torch.Tensor] = [None] * NUM_SCALES  # type: ignore[list-item]
        for i in range(4, -1, -1):
            x = self.upconv0[i](x)
            target = features[i - 1].shape[-2:] if i > 0 else size
            x = F.interpolate(x, size=tuple(target), mode=self.upsample, **_ALIGN[self.upsample])
            if i > 0:
                x = torch.cat([x, features[i - 1]], 1)
            x = self.upconv1[i](x)
            if i < NUM_SCALES:
                with _fp32_region(x):
                    out[i] = DISP_ALPHA * torch.sigmoid(self.dispconv[i](x.float())) + DISP_BETA
        return out


class DispResNet(nn.Module):
    """(B, 3, H, W) normalised image -> list of four (B, 1, H/2^s, W/2^s) disparities, s = 0..3."""

    def __init__(self, upsample: str = "nearest"):
        super().__init__()
        self.encoder = ResNet18Encoder(3)
        self.decoder = DepthDecoder(upsample)

    def forward(self, img: torch.Tensor) -> list[torch.Tensor]:
        return self.decoder(self.encoder(img), img.shape[-2:])

    def depth(self, img: torch.Tensor) -> torch.Tensor:
        """(B, 1, H, W) depth, 1 / disparity at full resolution."""
        return 1.0 / self.forward(img)[0]


class _PairRegressor(nn.Module):
    """ResNet-18 over the concatenated pair (6 channels), then SC-Depth's pose decoder head."""

    def __init__(self, outputs: int, scale: float, downsample: bool = False):
        super().__init__()
        self.encoder = ResNet18Encoder(6)
        self.squeeze = nn.Conv2d(ENCODER_CHANNELS[-1], 256, 1)
        self.head = nn.Sequential(
            nn.ReLU(inplace=True),
            nn.Conv2d(256, 256, 3, 1, 1),
            nn.ReLU(inplace=True),
            nn.Conv2d(256, 256, 3, 1, 1),
            nn.ReLU(inplace=True),
            nn.Conv2d(256, outputs, 1),
        )
        self.outputs = outputs
        self.scale = scale
        self.downsample = downsample

    def forward(self, img0: torch.Tensor, img1: torch.Tensor) -> torch.Tensor:
        x = torch.cat([img0, img1], 1)
        if self.downsample:  # the authors' ARN looks at half resolution (RectifyNet.forward)
            h, w = x.shape[-2:]
            x = F.interpolate(x, size=(h // 2, w // 2), mode="bilinear", align_corners=True)
        out = self.head[:-1](self.squeeze(self.encoder(x)[-1]))
        with _fp32_region(out):
            out = self.head[-1](out.float())
            return self.scale * out.mean(dim=(2, 3)).view(-1, self.outputs)


class PoseResNet(_PairRegressor):
    """(B, 3, H, W) x 2 -> (B, 6) pose of camera 0 in camera 1: (tx, ty, tz, rx, ry, rz).

    ``rotation_gain`` multiplies the three rotation outputs alone (1: the references' head).
    """

    def __init__(self, scale: float = POSE_SCALE, rotation_gain: float = 1.0):
        super().__init__(6, scale)
        self.rotation_gain = rotation_gain

    def forward(self, img0: torch.Tensor, img1: torch.Tensor) -> torch.Tensor:
        out = super().forward(img0, img1)
        if self.rotation_gain == 1.0:
            return out
        return torch.cat([out[:, :3], self.rotation_gain * out[:, 3:]], 1)


class RotationNet(_PairRegressor):
    """(B, 3, H, W) x 2 -> (B, 3) Euler rotation (radians) of camera 0 in camera 1 (the ARN).

    Unlike the pose network's, its output is not scaled by 0.01 (sc_depth_pl's RectifyNet).
    """

    def __init__(self):
        super().__init__(3, ROTATION_SCALE, downsample=True)


def init_from_imagenet(state: dict[str, torch.Tensor], *nets: nn.Module) -> None:
    """Load a torchvision ResNet-18 state dict into the encoder of each network."""
    for net in nets:
        load_pretrained(net.encoder, state)  # type: ignore[arg-type]
