import os

os.environ.setdefault("HF_HUB_OFFLINE", "1")
os.environ.setdefault("AION_CACHE", os.path.join(os.path.dirname(__file__), "..", ".cache"))
