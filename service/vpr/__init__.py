"""The algorithm library (thesis chs. 3-5): images, techniques, sequence methods, metrics, datasets.

OpenCV reads ``OPENCV_IO_MAX_IMAGE_PIXELS`` once, when ``cv2`` is first imported (a static of
imgcodecs), and then refuses in ``imdecode`` any image whose header declares more pixels. It is set
here, before any module of the library imports ``cv2``, to :data:`service.vpr.images.MAX_PIXELS`
(a second line behind the header check of :func:`service.vpr.images.decode_image`); an operator's
own value is kept.
"""
import os

os.environ.setdefault("OPENCV_IO_MAX_IMAGE_PIXELS", str(40_000_000))  # = images.MAX_PIXELS
