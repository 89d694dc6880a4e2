"""RSS-Net: the FCNN, the shard loader, the losses, a slim trainer and the evaluation.

- ``model.rssnet``   RSSNet(width) and its blocks (SeparableConv, Encoder, ASPP, Decoder)
- ``model.data``     ShardDataset: one split of a shard dataset as a stream of (radar, label)
- ``model.losses``   the paper's class weights from the manifest; weighted cross-entropy
- ``model.metrics``  confusion matrices, IoU, mIoU
- ``model.config``   TrainConfig (stages.yaml ``train:``) and load_train_config
- ``model.train``    ``python -m model.train --config stages.yaml [--key value ...]``
- ``model.evaluate`` ``python -m model.evaluate --config stages.yaml [--checkpoint PATH]``

Importing ``model`` (or ``model.config``) does not import torch.
"""
