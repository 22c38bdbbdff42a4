"""Perception: the view encoders and codebooks, the ambiguity of label views, the classifier, detection."""
