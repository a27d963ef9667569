"""From raw phone flash photos of a sample inside the printed marker frame to a capture.

Pipeline (:func:`process_raw_photos`):

1. read each photo (JPEG/PNG/TIFF, EXIF orientation honoured, 8 or 16 bit), detect the 16
   AprilTag 36h11 markers with OpenCV's ArUco module and match their corners to the frame
   **by tag id** (the newer official code pairs them in detection order, reference 8.12);
   the corner order is checked against a homography of the tag centres, so a print whose tags
   are rotated is still matched; measure the blur at the tag borders;
2. calibrate the camera from all photos with enough markers (``cv2.calibrateCamera`` on the
   planar corners), or take the intrinsics of a file; photos whose reprojection error stays
   large are left out and the calibration is repeated without them;
3. estimate each pose with ``solvePnP`` (IPPE, then Levenberg-Marquardt) and compute the camera
   centre ``C = -R^T t``; the material plane lies ``depth`` cm below the marker paper, so in the
   capture frame (material at z = 0) the camera is at ``C + (0, 0, depth)`` (the newer official
   code forgets this offset, reference 8.11); the flash is ``C + R^T offset``;
4. rectify: each output pixel's point on the material plane (z = -depth in the marker frame) is
   projected through the full lens model into the photo and sampled there
   (undistortion and the plane homography fused into one ``cv2.remap``, supersampled and
   area-averaged when the photo is finer than the output); the crop is the centre
   ``crop * size`` cm of the marker square (the authors' 1024 of 1600 px, 0.64 * size);
5. quality checks; a photo that fails one is left out with its reason, never silently.

Scale: a wrong ``size`` cannot be detected from the photos. A planar target of unknown size
seen by a camera of unknown focal length is scale-ambiguous: intrinsics and reprojection
errors do not change, every translation (and so every camera and flash position) scales by
``size_given / size_true``, and so does ``image_size``. All directions, hence the shading
model's angles, stay the same; only the 1/d^2 falloff changes, as if the light power were
``(size_true / size_given)^2`` times the written one (and ``depth`` keeps its given cm). The
fit then absorbs the error into the albedo scale. A warning flags camera distances that no
phone capture has (a size in mm or inches instead of cm, for example); the printed ruler is
how a user checks the print scale.
"""

from __future__ import annotations

from ..capture import DEFAULT_LIGHT_POWER  # noqa: F401 (the flash power the capture writes)
from .calibrate import (  # noqa: F401
    Calibration,
    Pose,
    calibrate,
    camera_position,
    estimate_pose,
    light_position,
)
from .config import (  # noqa: F401
    LENS_MODELS,
    PHOTO_EXTENSIONS,
    PLAUSIBLE_DISTANCE_CM,
    PREVIEW_MAX_SIDE,
    SATURATION_LEVEL,
    Intrinsics,
    ProgressFn,
    RectifyConfig,
    load_intrinsics,
)
from .detect import (  # noqa: F401
    Detection,
    coverage,
    detect_markers,
    edge_width,
)
from .output import (  # noqa: F401
    montage,
    write_raw_capture,
)
from .photos import (  # noqa: F401
    list_photos,
)
from .pipeline import (  # noqa: F401
    process_raw_photos,
)
from .report import (  # noqa: F401
    CaptureReport,
    PhotoReport,
    RawCaptureResult,
)
from .simulate import (  # noqa: F401
    look_at,
    simulate_photo,
)
from .warp import (  # noqa: F401
    rectify_photo,
    saturated_fraction,
)
