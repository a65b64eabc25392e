# LCF from a VGG16 conv trunk; weights from a local .npz (README: converting torchvision's vgg16).
defaults:
  - default
  - _self_
lcf:
  extractor: vgg16
  weights: ???
