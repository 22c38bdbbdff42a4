# @package group
# A generated pair for measuring a catalogue (`make bench-scale`): a short, wide bottle.
name: sauce_bottles
source: procedural
generator: bottle
variants: [hot, classic]
params:
  height_m: 0.18
  radius_m: 0.045
  brand: TANGY SAUCE
