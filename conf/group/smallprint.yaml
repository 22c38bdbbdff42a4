# @package _global_
# Two boxes with the same artwork, picture and flavour word; only a line of small print on the front
# differs ("ORIGINAL" or "REDUCED", about 1 cm tall on the 26 cm box): a difference of a few pixels.
# A group file may also set what its objects need beyond the defaults (here: a classifier that sees
# 128-px views trained in twin sets); a preset or an ARGS override still wins.
group:
  name: smallprint
  source: procedural
  generator: printbox
  variants: [original, reduced]
  params:
    size_m: [0.19, 0.07, 0.26]
    brand: OAT CRUNCH
    flavour: classic
    print_height: 0.04
classifier:
  view_px: 128   # the print is a pixel or two of a 64-px view, four of a 128-px one; the codebooks stay at 64 px
  twins: true    # the two boxes at one pose, under one augmentation: the print is all that differs
  mobilenet:
    frozen: 4    # the stride-8 blocks learn too: ImageNet's features there do not tell two words of print apart
  max_steps: 1000   # with them training, 300 steps were not enough (docs/results.md: smallprint rows)
