"""RSS-Net: the FCNN, the shard loader, the losses, a slim trainer and the evaluation."""
