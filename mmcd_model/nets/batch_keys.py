"""The keys of the batch dict the loader builds and the model, trainer, eval and stress read
(docs/model.md §4): one spelling, so a rename is a one-line change."""

from mmcd_data import schema

RGB = schema.MODALITY_RGB  # (B, V, 3, H, W) float32, ImageNet-normalised
RGB_MASK = f"{schema.MODALITY_RGB}_mask"  # (B, V) bool: which views have an image
LIDAR = schema.MODALITY_LIDAR  # (B, V, P, 4) float32, each agent's LiDAR frame
LIDAR_MASK = f"{schema.MODALITY_LIDAR}_mask"  # (B, V) bool: which views have a cloud
LIDAR_TO_EGO = "lidar_to_ego"  # (B, V, 4, 4) float32: agent LiDAR → ego LiDAR
EGO_TO_WORLD = "ego_to_world"  # (B, 4, 4) float64: ego LiDAR → world
BRAKE = "brake"  # (B,) float32 labels
SCENARIO = "scenario"  # list[str]
KEY = "key"  # list[str], the WebDataset sample keys
EGO_INDEX = 0  # the ego is view 0 of every sample
# Keys that are per-sample strings, not tensors (collated as lists).
STRING_KEYS = (KEY, SCENARIO)

# Auxiliary targets (mmcd_data.dataset.view_targets), in training batches only when the trainer
# asks for them; `mmcd_model.data.batch.model_view` removes them before a model sees a batch, and
# eval never
# decodes them.
TARGET_AVAILABLE = "target_available"  # (B,) bool: the sample has the hazard ground truth
TARGET_IN_VIEW = "target_in_view"  # (B, V) bool: the hazard is in that view's camera
TARGET_CENTRE = "target_centre"  # (B, V, 2) float32: its box centre (u, v) in [0, 1]
TARGET_SEEN = "target_seen"  # (B,) bool: some view has it
TARGET_HAZARD = "target_hazard"  # (B, 4) float32: x, y, vx, vy in the ego's ground frame
# ... and about every vehicle (view_targets.vehicle_targets), K = view_targets.MAX_VEHICLES slots
TARGET_ACTORS = "target_actors"  # (B,) bool: the sample has the actors' ground truth
TARGET_VEHICLE_KNOWN = "target_vehicle_known"  # (B, V) bool: the view's visibility is known
TARGET_VEHICLE_CENTRE = "target_vehicle_centre"  # (B, V, K, 2) float32: (u, v) of each seen vehicle
TARGET_VEHICLE_VALID = "target_vehicle_valid"  # (B, V, K) bool
TARGET_BEV_STATE = "target_bev_state"  # (B, K, 4) float32: x, y, vx, vy in the ego's ground frame
TARGET_BEV_VALID = "target_bev_valid"  # (B, K) bool: seen by some view
# ... and derived from the sample's own LiDAR at split time (mmcd_data.dataset.lidar_targets),
# which every recording with a camera and a LiDAR has: schema.TARGET_DEPTH_SHAPE,
# schema.OCCUPANCY_SHAPE
TARGET_DEPTH = "target_depth"  # (B, V, 48, 64) uint16 mm, 0 = no return in that cell
TARGET_DEPTH_KNOWN = "target_depth_known"  # (B, V) bool: the view has a depth map
TARGET_OCCUPANCY = "target_occupancy"  # (B, 3, 26, 16) uint8: returns by height band
TARGET_OCCUPANCY_KNOWN = "target_occupancy_known"  # (B,) bool: the sample has the grid
TARGET_KEYS = (
    TARGET_AVAILABLE, TARGET_IN_VIEW, TARGET_CENTRE, TARGET_SEEN, TARGET_HAZARD,
    TARGET_ACTORS, TARGET_VEHICLE_KNOWN, TARGET_VEHICLE_CENTRE, TARGET_VEHICLE_VALID,
    TARGET_BEV_STATE, TARGET_BEV_VALID,
    TARGET_DEPTH, TARGET_DEPTH_KNOWN, TARGET_OCCUPANCY, TARGET_OCCUPANCY_KNOWN,
)  # fmt: skip
