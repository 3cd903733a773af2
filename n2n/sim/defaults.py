"""The generator's defaults, in one import-free place: ``synthesize``, the ``synthetic`` dataset
plugin and ``n2n data synth`` all read them (the command line imports no numpy to show them)."""

EPISODES_PER_SCENARIO = 8        # episodes generated for each of the five scenarios
IMAGE_SIZE = (72, 96)            # (H, W) of the rendered frames
