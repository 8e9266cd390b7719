"""Hand capture: the MANO layer and stand-in hand, 2D detection, multi-view fitting, session IO, reconstruction.

Heavy pieces (torch fitting, MediaPipe) live in submodules and are imported where used.
"""
