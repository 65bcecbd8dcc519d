"""The detector: torchvision's Faster R-CNN whose first layer takes 1, 3 or 4 channels.

``build_model(modality, num_classes, ...)`` builds it from scratch (as the
paper does) with a trainable normalisation (BatchNorm, or GroupNorm, which
trains detectors from scratch better at batch 4). torchvision's default,
FrozenBatchNorm, is no normalisation at all without pretrained weights (and
its denormal floats made CPU steps 10x slower). The per-channel mean/std of
the dataset (``dataset.json``) normalise the input inside the model
(``GeneralizedRCNNTransform``), depth included, as the paper does.

Paired initialisation (``init_seed``): every parameter is drawn from a generator
seeded by ``(init_seed, parameter's module name)``, with torchvision's own rule for
that module (ResNet/MobileNet convs Kaiming-normal fan-out, FPN convs Kaiming-uniform
a = 1, RPN head normal std 0.01, linear layers PyTorch's default, norms 1 / 0). So the
rgb, depth and rgbd detectors of one seed start from the same weights in every layer
but the first convolution, and there each input channel's kernel slice is drawn from
``(init_seed, name, channel)``: the rgbd model's R, G, B kernels are the rgb model's and
its D kernel is the depth model's. The global torch RNG is left as it was.

Input contract (torchvision's): a list of ``C x H x W`` float tensors in 0..1,
``C`` = 3 (rgb: R, G, B), 1 (depth: D8 / 255) or 4 (rgbd); targets
``{"boxes": FloatTensor[N, 4] (x1, y1, x2, y2, pixels), "labels": Int64Tensor[N]}``
with labels 1..num_classes (0 is background).
"""

from __future__ import annotations

import hashlib
import math
from collections.abc import Callable, Sequence
from functools import partial

import torch
from torch import nn
from torchvision.models import resnet
from torchvision.models.detection import FasterRCNN
from torchvision.models.detection.anchor_utils import AnchorGenerator
from torchvision.models.detection.backbone_utils import BackboneWithFPN, mobilenet_backbone
from torchvision.models.detection.faster_rcnn import FastRCNNPredictor, TwoMLPHead
from torchvision.ops.feature_pyramid_network import LastLevelMaxPool

from rgbdman.backbones import (
    BN_EPS,
    EFFICIENTNET_LITE_NAMES,
    MidFusionBackbone,
    efficientnet_lite_fpn,
    expand_first_conv_weight,
    pretrained_weights_path,
)
from rgbdman.config import TrainConfig
from rgbdman.errors import ConfigError, InputError
from rgbdman.modality import CHANNELS, MODALITY_CHANNELS, check_modality

BACKBONES = ("resnet50", "resnet18", "mobilenet_v3_large", *EFFICIENTNET_LITE_NAMES)
NORMS = ("batch", "group")


def _norm_layer(norm: str) -> Callable[[int], nn.Module]:
    if norm == "batch":
        return nn.BatchNorm2d
    if norm == "group":

        def group_norm(c: int) -> nn.Module:
            groups = 32 if c % 32 == 0 else 8 if c % 8 == 0 else 1
            return nn.GroupNorm(groups, c)

        return group_norm
    raise ConfigError(f"norm must be one of {NORMS}, got {norm!r}")


def build_model(
    modality: str,
    num_classes: int,
    *,
    backbone: str = "resnet50",
    norm: str = "batch",
    image_mean: Sequence[float],
    image_std: Sequence[float],
    min_size: int = 800,
    max_size: int = 1333,
    rpn_pre_nms_top_n_train: int = 2000,
    rpn_post_nms_top_n_train: int = 2000,
    rpn_post_nms_top_n_test: int = 1000,
    box_batch_size_per_image: int = 512,
    box_detections_per_img: int = 100,
    box_score_thresh: float = 0.05,
    fpn_channels: int = 256,
    box_head_size: int = 1024,
    anchor_sizes: Sequence[int] | None = None,
    activation_checkpointing: bool = False,
    init_seed: int | None = None,
    pretrained: bool = False,
    fusion: str = "early",
    mid_fusion: str = "concat",
) -> FasterRCNN:
    """Faster R-CNN for ``modality`` ("rgb", "depth" or "rgbd") and ``num_classes`` object classes.

    Args:
        modality: picks the number of input channels (``MODALITY_CHANNELS``).
        num_classes: object classes, background excluded.
        backbone: "resnet50" (FPN, the paper's), "resnet18" (FPN) or "mobilenet_v3_large" (FPN).
        norm: "batch" (trainable BatchNorm) or "group" (GroupNorm).
        image_mean, image_std: per-channel normalisation, one value per input channel, 0..1 scale.
        min_size, max_size: GeneralizedRCNNTransform's resize bounds (pixels).
        rpn_*, box_*: torchvision's knobs; on a CPU the ROI head's 512 sampled boxes per image
            dominate a training step (128 halves it).
        fpn_channels: channels of every FPN level, RPN head and ROI features (torchvision: 256).
        box_head_size: width of the two fully connected layers of the box head (torchvision: 1024).
            On a CPU at small image sizes the FPN's stride-4 level and the box head dominate a
            step: 128 / 512 make a ResNet-18 step about twice as fast (docs/benchmarks.md).
        anchor_sizes: the anchor side (pixels, after the resize) of each feature map, finest
            first, one per map (torchvision: 32..512). Small images need smaller anchors. None:
            the backbone's own (:func:`default_anchor_sizes`).
        activation_checkpointing: recompute the ResNet stages' activations in the backward pass
            instead of keeping them (``torch.utils.checkpoint``): a paper-preset step on a CPU
            peaks at 5.5 GiB instead of 9.8 GiB. BatchNorm's running statistics are then
            updated twice per step (forward and recomputation), with the same batch statistics.
        init_seed: draw every initial weight from ``(init_seed, module name)`` (module docstring):
            the same seed gives the same weights across modalities except the first conv's
            extra or missing channels, and builds without touching the global RNG. None: the
            global RNG draws them in construction order (they then differ between modalities).
        pretrained: start the backbone body from ImageNet weights shipped in a wheel, nothing
            downloaded: efficientnet_lite0|1|2 with the ``pretrained`` extra (rgbdman.backbones;
            the first conv's depth kernel is the mean of the RGB kernels). The FPN, RPN and box
            head are new (seeded by ``init_seed``; the body keeps its weights). Other backbones
            raise ``PretrainedWeightsUnavailableError`` (use ``--init-weights PATH``). A model
            rebuilt to load a trained checkpoint needs ``pretrained=False`` (and no wheel).
        fusion: "early" (one body takes the 4-channel input: the paper's) or "mid" (rgbd, any
            backbone: an RGB body and a depth body whose maps ``mid_fusion`` merges before the
            FPN, :class:`rgbdman.backbones.MidFusionBackbone`). A mid-fusion model's RGB body
            starts as the rgb model's and its depth body as the depth model's: seeded alike, or,
            ``pretrained``, both with the ImageNet weights (the depth stem the mean of the RGB kernels).
        mid_fusion: "concat" (+ a 1x1 conv), "sum" or "max".

    Example:
        >>> m = build_model("rgbd", 9, backbone="resnet18", image_mean=[0.5] * 4, image_std=[0.25] * 4)
        >>> first_conv(m).in_channels, len(m.transform.image_mean)
        (4, 4)
    """
    channels = _check_channels_and_classes(modality, num_classes, image_mean, image_std)
    norm_layer = _norm_layer(norm)
    rng_state = torch.random.get_rng_state()  # construction draws from it; a seeded build gives it back
    if fpn_channels < 1 or box_head_size < 1:
        raise ConfigError(f"fpn_channels and box_head_size must be >= 1, got {fpn_channels}, {box_head_size}")
    sizes = default_anchor_sizes(backbone, min_size) if anchor_sizes is None else tuple(int(a) for a in anchor_sizes)
    if pretrained and backbone in BACKBONES and backbone not in EFFICIENTNET_LITE_NAMES:
        pretrained_weights_path(backbone)  # raises PretrainedWeightsUnavailableError: no offline weights
    body: nn.Module
    if fusion == "mid":
        body, anchor_generator, pretrained_bodies = _mid_fusion_backbone(
            modality, backbone, norm, norm_layer, fpn_channels=fpn_channels, sizes=sizes, mode=mid_fusion,
            pretrained=pretrained,
        )  # fmt: skip
    elif fusion == "early":
        body, anchor_generator, pretrained_body = _backbone_with_fpn(
            backbone, norm, norm_layer, channels=channels, fpn_channels=fpn_channels, sizes=sizes, pretrained=pretrained
        )
        _set_in_channels(body, channels)
        pretrained_bodies = () if pretrained_body is None else (pretrained_body,)
    else:
        raise ConfigError(f"fusion must be early or mid, got {fusion!r}")
    if activation_checkpointing:
        _checkpoint_stages(body, backbone)
    model = FasterRCNN(
        body,
        box_head=TwoMLPHead(fpn_channels * 7 * 7, box_head_size),
        box_predictor=FastRCNNPredictor(box_head_size, num_classes + 1),
        min_size=min_size,
        max_size=max_size,
        image_mean=list(image_mean),
        image_std=list(image_std),
        rpn_anchor_generator=anchor_generator,
        rpn_pre_nms_top_n_train=rpn_pre_nms_top_n_train,
        rpn_post_nms_top_n_train=rpn_post_nms_top_n_train,
        rpn_post_nms_top_n_test=rpn_post_nms_top_n_test,
        box_batch_size_per_image=box_batch_size_per_image,
        box_detections_per_img=box_detections_per_img,
        box_score_thresh=box_score_thresh,
    )
    if init_seed is not None:
        _seeded_init_keeping(model, init_seed, modality, pretrained_bodies)
        torch.random.set_rng_state(rng_state)
    return model


def _check_channels_and_classes(
    modality: str, num_classes: int, image_mean: Sequence[float], image_std: Sequence[float]
) -> int:
    """The number of input channels of ``modality``, after checking the mean/std have one value each."""
    check_modality(modality)
    channels = len(MODALITY_CHANNELS[modality])
    if len(image_mean) != channels or len(image_std) != channels:
        raise ConfigError(
            f"{modality} has {channels} channels but image_mean/image_std have "
            f"{len(image_mean)}/{len(image_std)} values"
        )
    if num_classes < 1:
        raise ConfigError(f"num_classes must be >= 1, got {num_classes}")
    return channels


#: feature maps of each backbone's FPN (MobileNet's 3 maps each take every size)
ANCHOR_MAPS = {"resnet50": 5, "resnet18": 5, "mobilenet_v3_large": 5, **{n: 4 for n in EFFICIENTNET_LITE_NAMES}}


def default_anchor_sizes(backbone: str, min_size: int) -> tuple[int, ...]:
    """The anchor sizes a backbone brings (pixels, after the resize): one per map, doubling from the finest.

    torchvision's 32 px at the finest map suits its 800-pixel images; below 600 pixels the finest
    anchor is 16 px (the twin's parts are 20-70 px at 640x400).

    Example:
        >>> default_anchor_sizes("resnet50", 800), default_anchor_sizes("efficientnet_lite0", 200)
        ((32, 64, 128, 256, 512), (16, 32, 64, 128))
        >>> default_anchor_sizes("resnet18", 240)
        (16, 32, 64, 128, 256)
    """
    if backbone not in ANCHOR_MAPS:
        raise ConfigError(f"backbone must be one of {sorted(ANCHOR_MAPS)}, got {backbone!r}")
    finest = 32 if min_size >= 600 else 16
    return tuple(finest << k for k in range(ANCHOR_MAPS[backbone]))


def _backbone_with_fpn(
    backbone: str,
    norm: str,
    norm_layer: Callable[[int], nn.Module],
    *,
    channels: int,
    fpn_channels: int,
    sizes: tuple[int, ...],
    pretrained: bool,
) -> tuple[nn.Module, AnchorGenerator, nn.Module | None]:
    """The backbone + FPN of ``backbone``, its anchor generator (``sizes``: one per map), and its pretrained body.

    The pretrained body (the part whose ImageNet weights a seeded initialisation keeps) is None
    unless ``pretrained`` with an EfficientNet-Lite.
    """
    body: nn.Module
    pretrained_body: nn.Module | None = None
    if backbone in ("resnet50", "resnet18"):
        if len(sizes) != 5:
            raise ConfigError(f"the ResNet FPN has 5 feature maps: give 5 anchor sizes, got {sizes}")
        # resnet_fpn_backbone with a choice of FPN width (same module names, so weights load alike)
        net = getattr(resnet, backbone)(weights=None, norm_layer=norm_layer)
        stage2 = net.inplanes // 8
        body = BackboneWithFPN(
            net,
            return_layers={"layer1": "0", "layer2": "1", "layer3": "2", "layer4": "3"},
            in_channels_list=[stage2 * 2 ** (i - 1) for i in (1, 2, 3, 4)],
            out_channels=fpn_channels,
            extra_blocks=LastLevelMaxPool(),
        )
        anchor_generator = AnchorGenerator(tuple((a,) for a in sizes), ((0.5, 1.0, 2.0),) * 5)
    elif backbone == "mobilenet_v3_large":
        if fpn_channels != 256:
            raise ConfigError("torchvision's MobileNet FPN has 256 channels: fpn_channels must be 256 with it")
        body = mobilenet_backbone(
            backbone_name=backbone, weights=None, fpn=True, norm_layer=norm_layer, trainable_layers=6
        )
        # its FPN returns 3 maps: every size on each map (as torchvision's own builder does)
        anchor_generator = AnchorGenerator((sizes,) * 3, ((0.5, 1.0, 2.0),) * 3)
    elif backbone in EFFICIENTNET_LITE_NAMES:
        if len(sizes) != 4:
            raise ConfigError(
                f"the EfficientNet-Lite FPN has 4 maps (strides 8 to 64): give 4 anchor sizes, got {sizes}"
            )
        lite = efficientnet_lite_fpn(
            backbone,
            in_channels=channels,
            fpn_channels=fpn_channels,
            # the weights' epsilon 1e-3; PyTorch's momentum 0.1, not TF's 0.01: the running statistics
            # must follow the new data (and depth) within a training of ~100 steps
            norm_layer=partial(nn.BatchNorm2d, eps=BN_EPS) if norm == "batch" else norm_layer,
            pretrained=pretrained,
        )
        body, pretrained_body = lite, (lite.body if pretrained else None)
        anchor_generator = AnchorGenerator(tuple((a,) for a in sizes), ((0.5, 1.0, 2.0),) * 4)
    else:
        raise ConfigError(f"backbone must be one of {BACKBONES}, got {backbone!r}")
    return body, anchor_generator, pretrained_body


def _mid_fusion_backbone(
    modality: str,
    backbone: str,
    norm: str,
    norm_layer: Callable[[int], nn.Module],
    *,
    fpn_channels: int,
    sizes: tuple[int, ...],
    mode: str,
    pretrained: bool,
) -> tuple[MidFusionBackbone, AnchorGenerator, tuple[nn.Module, ...]]:
    """Two bodies of ``backbone`` (RGB 3 channels, depth 1) fused at the FPN's inputs, anchors, pretrained bodies.

    Each body is the body of the early-fusion backbone of the rgb (depth) model
    (:func:`_backbone_with_fpn`: the same modules, names and, ``pretrained``, weights; their FPNs are
    dropped); the fused maps feed one new FPN with the early-fusion model's anchors. The pretrained
    bodies (both, or none) are those whose weights a seeded initialisation keeps.
    """
    if modality != "rgbd":
        raise ConfigError(f"mid fusion fuses an RGB and a depth body: it takes modality rgbd, got {modality}")
    bodies: list[nn.Module] = []
    pretrained_bodies: list[nn.Module] = []
    for channels in (3, 1):
        with_fpn, anchor_generator, pretrained_body = _backbone_with_fpn(
            backbone, norm, norm_layer, channels=channels, fpn_channels=fpn_channels, sizes=sizes, pretrained=pretrained
        )
        _set_in_channels(with_fpn, channels)
        bodies.append(with_fpn.get_submodule("body"))
        pretrained_bodies += [] if pretrained_body is None else [pretrained_body]
    # the FPN's inputs, finest first: the input channels of its 1x1 lateral convolutions
    in_channels_list = [first_conv(b).in_channels for b in with_fpn.get_submodule("fpn.inner_blocks").children()]
    body = MidFusionBackbone(bodies[0], bodies[1], in_channels_list, fpn_channels, mode)
    return body, anchor_generator, tuple(pretrained_bodies)


def _checkpoint_stages(body: nn.Module, backbone: str) -> None:
    """Wrap the ResNet stages of ``body`` (both bodies of mid fusion) in :class:`_Checkpointed`."""
    if backbone not in ("resnet50", "resnet18"):
        raise ConfigError("activation_checkpointing is implemented for the ResNet backbones")
    for net in (body.body, getattr(body, "depth_body", None)):
        for stage in ("layer1", "layer2", "layer3", "layer4") if net is not None else ():
            setattr(net, stage, _Checkpointed(getattr(net, stage)))


def _input_convs(model: nn.Module, modality: str) -> dict[nn.Module, list[str]]:
    """The convolutions that see the input, each with the names of its input channels."""
    backbone = getattr(model, "backbone", None)
    if isinstance(backbone, MidFusionBackbone):
        return {first_conv(backbone.body): ["R", "G", "B"], first_conv(backbone.depth_body): ["D"]}
    return {first_conv(model): [CHANNELS[c] for c in MODALITY_CHANNELS[modality]]}


def _seeded_init_keeping(
    model: FasterRCNN, seed: int, modality: str, pretrained_bodies: Sequence[nn.Module] = ()
) -> None:
    """:func:`seeded_init` of ``model``, then each of ``pretrained_bodies`` (parts of it) given its weights back."""
    kept = [{k: v.clone() for k, v in b.state_dict().items()} for b in pretrained_bodies]
    seeded_init(model, seed, modality)
    for body, state in zip(pretrained_bodies, kept, strict=True):  # seeded FPN and heads, pretrained bodies
        body.load_state_dict(state)


def _generator(*key: int | str) -> torch.Generator:
    digest = hashlib.sha256("/".join(str(k) for k in key).encode()).digest()
    return torch.Generator().manual_seed(int.from_bytes(digest[:8], "little") & (2**63 - 1))


@torch.no_grad()
def seeded_init(model: FasterRCNN, seed: int, modality: str) -> None:
    """Re-initialise every parameter of ``model`` from ``(seed, module name)`` with torchvision's rule.

    The module name is the one without activation checkpointing's ``.inner`` (the same seed gives the
    same weights with and without it). Norm layers get weight 1, bias 0 and fresh running statistics.

    Raises:
        NotImplementedError: a module with parameters that no rule covers (a new layer type).
    """
    input_convs = _input_convs(model, modality)
    for raw_name, m in model.named_modules():
        if not any(True for _ in m.parameters(recurse=False)):
            continue
        # mid fusion's depth body is drawn as the depth model's body (the paired design)
        name = raw_name.replace(".inner.", ".").replace("backbone.depth_body.", "backbone.body.")
        g = _generator(seed, name)
        if isinstance(m, (nn.BatchNorm2d, nn.GroupNorm)):
            m.reset_parameters()
        elif isinstance(m, nn.Conv2d) and name.startswith("backbone.body."):
            if m in input_convs:  # one kernel slice per input channel, by channel name
                for k, ch in enumerate(input_convs[m]):
                    w = torch.empty_like(m.weight[:, :1], memory_format=torch.contiguous_format)  # one draw order
                    nn.init.kaiming_normal_(
                        w, mode="fan_out", nonlinearity="relu", generator=_generator(seed, name, ch)
                    )
                    m.weight[:, k : k + 1] = w
            else:
                nn.init.kaiming_normal_(m.weight, mode="fan_out", nonlinearity="relu", generator=g)
            if m.bias is not None:
                nn.init.zeros_(m.bias)
        elif isinstance(m, nn.Conv2d) and name.startswith(("backbone.fpn.", "backbone.fuse.")):
            nn.init.kaiming_uniform_(m.weight, a=1, generator=g)
            if m.bias is not None:
                nn.init.zeros_(m.bias)
        elif isinstance(m, nn.Conv2d) and name.startswith("rpn.head."):
            nn.init.normal_(m.weight, std=0.01, generator=g)
            if m.bias is not None:
                nn.init.zeros_(m.bias)
        elif isinstance(m, nn.Linear) and name.startswith("roi_heads."):
            nn.init.kaiming_uniform_(m.weight, a=math.sqrt(5), generator=g)  # nn.Linear.reset_parameters
            if m.bias is not None:
                bound = 1 / math.sqrt(m.weight.shape[1])
                nn.init.uniform_(m.bias, -bound, bound, generator=g)
        else:
            raise NotImplementedError(f"seeded_init has no rule for {raw_name} ({type(m).__name__})")


class _Checkpointed(nn.Module):
    """Runs ``inner`` under ``torch.utils.checkpoint`` while training (activations recomputed in backward)."""

    def __init__(self, inner: nn.Module) -> None:
        super().__init__()
        self.inner = inner

    def forward(self, x: torch.Tensor) -> torch.Tensor:
        if self.training and torch.is_grad_enabled():
            from torch.utils.checkpoint import checkpoint

            return checkpoint(self.inner, x, use_reentrant=False)
        return self.inner(x)


def first_conv(model: nn.Module) -> nn.Conv2d:
    """The detector's first convolution (the one that sees the input channels)."""
    for m in model.modules():
        if isinstance(m, nn.Conv2d):
            return m
    raise InputError("model", "model has no convolution")


def _set_in_channels(body: nn.Module, channels: int) -> None:
    conv = first_conv(body)
    if conv.in_channels == channels:
        return
    new = nn.Conv2d(
        channels,
        conv.out_channels,
        kernel_size=conv.kernel_size,  # type: ignore[arg-type]
        stride=conv.stride,  # type: ignore[arg-type]
        padding=conv.padding,  # type: ignore[arg-type]
        bias=conv.bias is not None,
    )
    for module in body.modules():
        for child_name, child in module.named_children():
            if child is conv:
                setattr(module, child_name, new)
                return


def load_init_weights(model: FasterRCNN, state_dict: dict[str, torch.Tensor], modality: str) -> list[str]:
    """Initialise ``model`` from a torchvision state dict on disk (nothing is downloaded).

    The first conv's RGB kernel is adapted with :func:`expand_first_conv_weight`;
    keys whose shape does not fit (e.g. the box predictor of another class count)
    are skipped and returned.
    """
    own = model.state_dict()
    conv_key = next(k for k in own if k.endswith("weight") and own[k].ndim == 4)
    skipped, loadable = [], {}
    for k, v in state_dict.items():
        key = k if k in own else f"backbone.body.{k}" if f"backbone.body.{k}" in own else None
        if key is None:
            skipped.append(k)
            continue
        if key == conv_key and v.ndim == 4 and v.shape[1] == 3:
            v = expand_first_conv_weight(v, modality)
        if own[key].shape != v.shape:
            skipped.append(k)
            continue
        loadable[key] = v
    model.load_state_dict(loadable, strict=False)
    return skipped


def model_from_config(
    config: TrainConfig,
    num_classes: int,
    *,
    image_mean: Sequence[float],
    image_std: Sequence[float],
    pretrained: bool = False,
) -> FasterRCNN:
    """The untrained detector of a TrainConfig (``build_model`` with the config's model fields).

    Its initial weights are drawn from the config's seed (the same for every modality except the
    first conv's extra or missing channels). ``pretrained`` loads the body's shipped ImageNet weights
    (``config.pretrained`` at the start of training; a model rebuilt for a checkpoint needs none).
    """
    c = config
    return build_model(
        c.modality, num_classes, backbone=c.backbone, norm=c.norm, image_mean=image_mean, image_std=image_std,
        min_size=c.min_size, max_size=c.max_size, rpn_pre_nms_top_n_train=c.rpn_pre_nms_top_n_train,
        rpn_post_nms_top_n_train=c.rpn_post_nms_top_n_train, rpn_post_nms_top_n_test=c.rpn_post_nms_top_n_test,
        box_batch_size_per_image=c.box_batch_size_per_image, box_detections_per_img=c.box_detections_per_img,
        fpn_channels=c.fpn_channels, box_head_size=c.box_head_size, anchor_sizes=c.anchor_sizes,
        activation_checkpointing=c.activation_checkpointing, init_seed=c.seed, pretrained=pretrained,
        fusion=c.fusion, mid_fusion=c.mid_fusion,
    )  # fmt: skip
