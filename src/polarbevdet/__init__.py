"""polarbevdet: pure-PyTorch PolarBEVDet with nuScenes tooling.

Importing the package imports nothing heavy: the metric path (`polarbevdet.eval`) must stay free of torch.
"""

__version__ = "0.1.0"
