"""Self-supervised depth training on weakrect data: SC-Depth (Bian et al. 2019/2021) and the
Auto-Rectify Network (Bian et al., TPAMI 2021), written in plain PyTorch.

Modules: ``resnet`` (ResNet-18, torchvision names), ``networks``, ``geometry`` (warps), ``losses``,
``data`` (shards as a Dataset, augmentation), ``trainer`` (``train``), ``evaluate`` (``evaluate``),
``commands`` (the click commands). Importing this package does not import torch-heavy modules.
"""
