import os
import sys

import matplotlib

matplotlib.use("Agg")

# engine test nodes register themselves on import
sys.path.insert(0, os.path.dirname(__file__))
