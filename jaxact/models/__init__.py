"""ACT and its vision backbones, in Flax linen (pure init/apply)."""

from jaxact.models.act import (  # noqa: F401
    ACT,
    ACTConfig,
    act_loss,
    backbone_features,
    init_params,
    kl_divergence,
    masked_l1,
)
from jaxact.models.backbones import (  # noqa: F401
    BACKBONES,
    DinoV2,
    ResNet18,
    SmallCNN,
    dinov2_key_map,
    load_dinov2_safetensors,
    make_backbone,
)
