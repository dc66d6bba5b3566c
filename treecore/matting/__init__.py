"""Alpha matting of photos without alpha (paper §4, Eq. 3); see :mod:`treecore.matting.api`."""
from .api import (Matte, auto_trimap, background_model, matte_folder, matte_image,
                  read_trimap)

__all__ = ["Matte", "auto_trimap", "background_model", "matte_folder",
           "matte_image", "read_trimap"]
