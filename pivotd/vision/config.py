"""Parameters of the vision pipeline in one frozen dataclass (later loaded from YAML)."""

from __future__ import annotations

from dataclasses import dataclass, field
from typing import Literal

#: the data-selection methods a config may name; pivotd.vision.methods.REGISTRY implements
#: exactly these (checked where the registry is built)
ALL_METHODS: tuple[str, ...] = ("poly", "bayes", "svr", "ransac", "curvature", "raw")


@dataclass(frozen=True)
class VisionConfig:
    """Every parameter of :func:`pivotd.vision.locate` and :func:`pivotd.vision.difference`.

    Pre-processing (thesis 7.1.2), on the decimated frame and on the tip ROI:

    * ``blur_ksize``: Gaussian kernel size (px, odd) before Otsu's threshold.
    * ``opening_ksize``: square structuring element (px, odd) of the morphological opening.
    * ``decimation``: factor (px per coarse px) of the frame used to find the tool.
    * ``min_tool_area_px``: smallest silhouette area accepted as the tool (full-frame px^2).

    Tool and tip (Programs 6-8):

    * ``entry_side``: "right" (the tool enters from the right, its tip points left) or "left".
    * ``x_image_y_sign`` / ``y_image_y_sign``: +1 if the image y axis follows the robot axis
      (x for the x camera, y for the y camera), -1 if it is reversed.
    * ``min_tilt_deg`` / ``max_tilt_deg``: tilt range (deg) accepted. -1 is the robot's
      lower tilt limit (the pose planner may use it; the projection of Eq. 97 holds for any
      tilt whose axis is not perpendicular to the image). 50 is the imaging limit of the
      issue and of ``safety.max_tilt_deg`` (the tests and the benchmark cover 0-50 deg); a cell
      that raises ``safety.max_tilt_deg`` above 50 must raise this one too.
    * ``tip_area_px``: contour points within this distance (px) of the tip point form the tip
      area (250 px keeps about 176 deg of a 180 px radius tip).
    * ``tip_area_radius_factor``: for smaller tips the distance shrinks to this factor times
      the estimated tip radius (1.39: +-88 deg of arc); None keeps ``tip_area_px`` fixed.
    * ``roi_margin_px``: margin (px) of the tip ROI around the tip area.
    * ``border_margin_px``: a tip area closer than this (px) to the image border is refused.

    Edges:

    * ``edges``: "subpixel" (iso-contour at the mid level of the flat-field-normalised,
      blurred ROI) or "pixel" (the thesis's pixel contour from findContours).
    * ``subpixel_blur_sigma_px``: extra Gaussian smoothing (px) before the iso-contour.
    * ``edge_position``: "profile" (the mid-level points moved onto the geometric edge of the
      view's fitted edge model: blur, halo/fringe, levels, :mod:`pivotd.vision.edgeprofile`)
      or "mid-level" (the iso-contour itself, exact only for a symmetric step edge).
    * ``stem_axis``: also measure the body's axis (the midline of its two edges, cut from past
      the ball to the frame edge) and the tip centre's offset from it
      (:mod:`pivotd.vision.stemaxis`, the tool-health figures; 1.5-2.5 ms a view). Off for
      locating the tip; the jobs that report the tool's health turn it on
      (``CalibrationJob.measures_health``).

    Data selection (registry names in ``methods``):

    * ``selection_k``: points within ``selection_k`` standard deviations of the prediction
      (regressions) are kept; ``selection_floor_px``: smallest acceptance distance (px).
    * ``poly_degree`` / ``poly_alpha``: degree and L2 weight of the regularised polynomial
      regression of the radius over the polar angle (the Bayesian ridge uses the same degree).
    * ``svr_max_points``, ``svr_c``, ``svr_gamma``, ``svr_epsilon_px``: SVR (RBF) training
      subsample size, C, kernel gamma (on the angle scaled to [-1, 1]) and epsilon (px).
    * ``ransac_iterations``, ``ransac_threshold_px``, ``ransac_threshold_pixel_edges_px``,
      ``ransac_seed``: RANSAC circle trials, inlier distance (px) for sub-pixel and pixel edges,
      and the seed of its (deterministic) sampling; ``ransac_batch`` trials are drawn at a time
      until the best circle has (1 - ``ransac_outlier_fraction``) n inliers (Program 4's
      consensus stop) or ``ransac_iterations`` are spent.
    * ``curvature_step``: index offset n of the Menger curvature triples;
      ``curvature_range`` / ``curvature_range_pixel_edges``: accepted curvature relative to
      1/r of the raw fit for sub-pixel / pixel edges (pixel edges are noisier);
      ``curvature_neighbours``: k neighbours on each side that must also be accepted.

    Plausibility of a method's circle (an implausible one is dropped, see
    :func:`pivotd.vision.locate.implausible`): ``plausible_radius_factor``: (low, high) range
    of the radius relative to the tip-area distance (the tip area is at most 1.39 r for a
    small tip, 250 px for a large one); ``plausible_centre_factor``: the centre must lie
    within this fraction of r of the point one radius behind the tip point along the tool axis;
    ``plausible_min_arc_deg``: smallest angular span (deg) of the selected points about the
    centre; ``min_score``: a winner whose normalised fit value (-1..1) is below this is refused
    (VisionError), as is a view where no method's circle is plausible; ``winner_margin``: fit
    values within this of the best count as equal, and of those the circle fitted to the most
    points wins (0: the best fit value alone).

    Sphere arc (:mod:`pivotd.vision.arc`): with ``arc_selection`` (default) the
    methods choose from the spherical arc between the tangent points instead of the tip area.
    ``arc_search_factor``: the outline searched reaches this many tip radii from the tip point
    (2.05: up to +-180 deg of arc, a ball on a thin stem), at most ``arc_search_max_px``.
    ``tip_radius_px``: the tool table's tip radius times PPMM (a prior; None: estimated).
    ``arc_consensus_px`` / ``arc_consensus_pixel_edges_px``: inlier distance of the consensus
    circle; ``arc_noise_k``, ``arc_min_band_px``: on-circle band k sigma (at least the floor);
    ``arc_gap_px``: gaps (dust) bridged; ``arc_min_run_deg``: shortest arc; ``arc_flank_px``:
    outline beyond an arc end fitted by a line; ``arc_tangent_px`` (pixel edges:
    ``arc_tangent_pixel_edges_px``): a line this close to tangent is a tangent flank;
    ``arc_corner_guard_px``: arc length left out before a corner; ``arc_prior_tolerance``:
    relative radius range about ``tip_radius_px``; ``arc_max_points``: the arc's points are
    thinned evenly to at most this many for the methods.

    Circle fit: ``lm_max_iterations`` of Levenberg-Marquardt, started from the Hyper fit.

    Fit value (Eq. 98-102): ``fit_ring_px`` (N, px) width of the reward band around the
    reference contour; ``fit_grid_margin_px``: margin (px) of the target grid.
    """

    blur_ksize: int = 5
    opening_ksize: int = 5
    decimation: int = 4
    min_tool_area_px: float = 20000.0
    entry_side: Literal["right", "left"] = "right"
    x_image_y_sign: int = 1
    y_image_y_sign: int = 1
    min_tilt_deg: float = -1.0
    max_tilt_deg: float = 50.0
    tip_area_px: float = 250.0
    tip_area_radius_factor: float | None = 1.39
    roi_margin_px: int = 16
    border_margin_px: int = 3
    edges: Literal["subpixel", "pixel"] = "subpixel"
    subpixel_blur_sigma_px: float = 1.0
    edge_position: Literal["profile", "mid-level"] = "profile"
    stem_axis: bool = False
    methods: tuple[str, ...] = field(default=ALL_METHODS)
    selection_k: float = 3.0
    selection_floor_px: float = 0.05
    poly_degree: int = 6
    poly_alpha: float = 1e-3
    svr_max_points: int = 80
    svr_c: float = 10.0
    svr_gamma: float = 4.0
    svr_epsilon_px: float = 0.05
    ransac_iterations: int = 128
    ransac_batch: int = 16
    ransac_outlier_fraction: float = 0.1
    ransac_threshold_px: float = 0.3
    ransac_threshold_pixel_edges_px: float = 1.0
    ransac_seed: int = 0
    curvature_step: int = 25
    curvature_range: tuple[float, float] = (0.8, 1.25)
    curvature_range_pixel_edges: tuple[float, float] = (0.6, 1.6)
    curvature_neighbours: int = 3
    plausible_radius_factor: tuple[float, float] = (0.4, 4.0)
    plausible_centre_factor: float = 0.5
    plausible_min_arc_deg: float = 40.0
    min_score: float = 0.0
    winner_margin: float = 0.002
    arc_selection: bool = True
    arc_search_factor: float = 2.05
    arc_search_max_px: float = 640.0
    tip_radius_px: float | None = None
    arc_consensus_px: float = 0.6
    arc_consensus_pixel_edges_px: float = 1.5
    arc_noise_k: float = 4.0
    arc_min_band_px: float = 0.06
    arc_gap_px: float = 14.0
    arc_min_run_deg: float = 6.0
    arc_flank_px: float = 18.0
    arc_tangent_px: float = 0.6
    arc_tangent_pixel_edges_px: float = 1.5
    arc_corner_guard_px: float = 4.0
    arc_prior_tolerance: float = 0.3
    arc_max_points: int = 400
    lm_max_iterations: int = 20
    fit_ring_px: float = 6.0
    fit_grid_margin_px: int = 12
    fit_inlier_px: float = 0.5
    fit_inlier_pixel_edges_px: float = 1.5

    def __post_init__(self) -> None:
        # YAML gives lists: keep the frozen config hashable
        for key in ("methods", "curvature_range", "curvature_range_pixel_edges",
                    "plausible_radius_factor"):
            value = getattr(self, key)
            if isinstance(value, str) or not isinstance(value, (list, tuple)):
                raise ValueError(f"{key} must be a list, got {value!r}")
            object.__setattr__(self, key, tuple(value))
        if not 0.0 <= float(self.winner_margin) < 1.0:
            raise ValueError(f"winner_margin must be in [0, 1) (a fit-value difference), got "
                             f"{self.winner_margin!r}")
        for key in ("curvature_range", "curvature_range_pixel_edges"):
            lo, hi = getattr(self, key)
            if not 0 < lo < 1 < hi:
                raise ValueError(f"{key} must be (low < 1 < high) relative to 1/r, got {(lo, hi)}")

        for name in self.methods:
            if name not in ALL_METHODS:
                known = ", ".join(sorted(ALL_METHODS))
                raise ValueError(f"unknown data-selection method {name!r}; known: {known}")
        if not self.methods:
            raise ValueError("at least one data-selection method is needed")
        for key in ("blur_ksize", "opening_ksize"):
            v = getattr(self, key)
            if v < 1 or v % 2 == 0:
                raise ValueError(f"{key} must be a positive odd number of px, got {v}")
        if self.decimation < 1:
            raise ValueError(f"decimation must be >= 1, got {self.decimation}")
        if self.entry_side not in ("right", "left"):
            raise ValueError(f"entry_side must be 'right' or 'left', got {self.entry_side!r}")
        if self.edges not in ("subpixel", "pixel"):
            raise ValueError(f"edges must be 'subpixel' or 'pixel', got {self.edges!r}")
        if self.edge_position not in ("profile", "mid-level"):
            raise ValueError("edge_position must be 'profile' or 'mid-level', got "
                             f"{self.edge_position!r}")
        for key in ("x_image_y_sign", "y_image_y_sign"):
            if getattr(self, key) not in (1, -1):
                raise ValueError(f"{key} must be +1 or -1")
        if self.tip_area_px <= 0:
            raise ValueError("tip_area_px must be > 0")
        if not self.min_tilt_deg <= self.max_tilt_deg:
            raise ValueError("min_tilt_deg must be <= max_tilt_deg")
        if not 0.0 <= self.ransac_outlier_fraction < 1.0:
            raise ValueError("ransac_outlier_fraction must be within 0..1, got "
                             f"{self.ransac_outlier_fraction}")
        if self.ransac_batch < 1 or self.ransac_iterations < 1:
            raise ValueError("ransac_batch and ransac_iterations must be >= 1")
        if self.tip_radius_px is not None and not self.tip_radius_px > 0:
            raise ValueError(f"tip_radius_px must be > 0 px, got {self.tip_radius_px}")
        if not 1.0 <= self.arc_search_factor <= 2.5:
            raise ValueError("arc_search_factor must be within 1..2.5 tip radii, "
                             f"got {self.arc_search_factor}")
        lo, hi = self.plausible_radius_factor
        if not 0 < lo < hi:
            raise ValueError(f"plausible_radius_factor must be (0 < low < high), got {(lo, hi)}")

    def arc_settings(self):
        """The :class:`pivotd.vision.arc.ArcSettings` for the configured edge kind."""
        from pivotd.vision.arc import ArcSettings

        pixel = self.edges == "pixel"
        return ArcSettings(
            consensus_px=self.arc_consensus_pixel_edges_px if pixel else self.arc_consensus_px,
            noise_k=self.arc_noise_k, min_band_px=self.arc_min_band_px, gap_px=self.arc_gap_px,
            min_run_deg=self.arc_min_run_deg, flank_px=self.arc_flank_px,
            tangent_px=self.arc_tangent_pixel_edges_px if pixel else self.arc_tangent_px,
            corner_guard_px=self.arc_corner_guard_px,
            prior_tolerance=self.arc_prior_tolerance, seed=self.ransac_seed)

    def fit_inlier_px_for(self) -> float:
        """The sphere-inlier distance (px) for the configured edge kind."""
        return self.fit_inlier_pixel_edges_px if self.edges == "pixel" else self.fit_inlier_px

    def image_y_sign(self, view: str) -> int:
        """The image-y sign of the given view ("x" or "y")."""
        return self.x_image_y_sign if view == "x" else self.y_image_y_sign
