"""Model zoo: PTv3 U-Net, PL-VAE, geometric reasoning, heads and losses."""
