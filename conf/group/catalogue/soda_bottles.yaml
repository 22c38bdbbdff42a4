# @package group
# A generated pair for measuring a catalogue (`make bench-scale`): a tall, thin bottle.
name: soda_bottles
source: procedural
generator: bottle
variants: [blueberry, honey]
params:
  height_m: 0.26
  radius_m: 0.03
  brand: SPARKLE
