"""Tools around the product: the demo, benchmarks, scorers against synthetic truth, the soak, running the live
system on this machine, the segmentation viewer, synthetic recordings and the umbrella command ``vhcap``."""
