"""The active loop: the object a robot calls, the policies, the next-view search, their evaluation."""
