"""The demos: the pipelines in pipelines/demo.yaml and libero_demo.yaml call these."""
