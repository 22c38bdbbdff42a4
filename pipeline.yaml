# The DAG: stage -> the module that implements it and the stages whose artifacts it reads.
# Read by aoc_core.runner.pipeline; `make <stage>` runs a stage and everything upstream of it.
stages:
  objects:
    module: stages.objects
    deps: []
    description: source meshes of the group (generated, or the user's files)
  cleanup:
    module: stages.cleanup
    deps: [objects]
    description: pymeshlab cleanup, metres, centred on the bbox
  render:
    module: stages.render
    deps: [cleanup]
    description: clean views on the Fibonacci x in-plane grid, tight square crops
  encoder:
    module: stages.encoder
    deps: [cleanup, render]
    description: the view encoder (encoder=mobilenet, frozen ImageNet features; encoder=aae, the paper's joint AAE trained with Lightning)
  codebook:
    module: stages.codebook
    deps: [cleanup, render, encoder]
    description: per-object codebooks of the encoder's template embeddings over a dense rotation grid
  rank:
    module: stages.rank
    deps: [cleanup, render, encoder, codebook]
    description: ambiguity of every label view (codebook start + descent search), checked against the difference masks
  record:
    module: stages.record
    deps: [objects, cleanup]
    description: simulated robot-camera recordings (circles around each object on a table), BOP format
  split:
    module: stages.split
    deps: [render, rank]
    description: the training views with ambiguity <= split.threshold
  classifier:
    module: stages.classifier
    deps: [cleanup, render, split]
    description: the classifier (MobileNetV2 on the encoder's trunk, or the paper's ResNet-18) fine-tuned with Lightning on the split's views, augmented as the AAE's inputs
  validate:
    module: stages.validate
    deps: [cleanup, render, rank, record, classifier]
    description: classifier accuracy on the recorded frames, by the ambiguity of the true view
  reachability:
    module: stages.reachability
    deps: [cleanup, record]
    description: which candidate and recorded camera poses the robot (Franka Panda in PyBullet) reaches
  active:
    module: stages.active
    deps: [objects, cleanup, render, encoder, codebook, rank, classifier, record, reachability]
    description: active classification evaluated offline on the recordings and online in simulation
  compare:
    module: stages.compare
    deps: [cleanup, render, encoder, rank]
    description: the AAE metric against pixel MSE, SIFT and a CNN embedding; stability under other lights
