"""autolabel: 3D fingertip pose labels from two-mirror phone footage by differentiable rendering.

Conventions, stated once (DESIGN.md): millimetres, radians, pixels. The phone frame has its
origin at the middle of the top bezel, x to the right seen from the front, y toward the top
edge (the screen lies at y < 0), z out of the screen toward the user. Cameras follow OpenCV:
``X_cam = R @ X_phone + t``, pixel (0, 0) is the centre of the top-left pixel. Views are
``rear`` and ``top``; hands ``left``/``right``; digits ``thumb``/``index``. A pose maps the
phalanx-mesh frame to the phone frame.
"""

__version__ = "0.1.0"
