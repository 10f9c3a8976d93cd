import os

os.environ.setdefault("CKIL_NO_PROGRESS", "1")
