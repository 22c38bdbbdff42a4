# Two boxes with the same artwork, picture and flavour word; only a line of small print on the front
# differs ("ORIGINAL" or "REDUCED", about 1 cm tall on the 26 cm box): a difference of a few pixels.
name: smallprint
source: procedural
generator: printbox
variants: [original, reduced]
params:
  size_m: [0.19, 0.07, 0.26]
  brand: OAT CRUNCH
  flavour: classic
  print_height: 0.04
