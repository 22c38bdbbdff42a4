# The paper's joint Augmented Autoencoder, trained here (settings under `aae:` in config.yaml).
kind: aae
