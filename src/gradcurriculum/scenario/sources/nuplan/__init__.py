"""nuPlan source: log databases (``.db``) + vector maps (``map.gpkg``) -> scenario store.

Pure Python (sqlite3, numpy, shapely, pyproj); no nuplan-devkit. Formats as in
``reference/nuplan-format.md``; features by the one builder ``scenario.features.extract_features``.

    from gradcurriculum.scenario.sources.nuplan import import_nuplan
    report = import_nuplan("nuplan-v1.1/splits/mini", "nuplan-maps-v1.0", "data/nuplan_mini", workers=8)
"""

from gradcurriculum.scenario.sources.nuplan.convert import (
    NuPlanImportError,
    NuPlanImportReport,
    build_world_scene,
    convert_log_scenarios,
    find_db_files,
    import_nuplan,
    present_frame,
    scenario_frames,
)
from gradcurriculum.scenario.sources.nuplan.gpkg import GpkgError, parse_gpkg_geom, parse_gpkg_header
from gradcurriculum.scenario.sources.nuplan.logs import LogError, NuPlanLog, quaternion_yaw, read_log
from gradcurriculum.scenario.sources.nuplan.maps import MapError, NuPlanMap, load_map, map_gpkg_path, read_map
from gradcurriculum.scenario.sources.nuplan.selection import (
    GAMEFORMER14,
    Candidate,
    find_candidates,
    parse_types,
    select_scenarios,
)

__all__ = [
    "GAMEFORMER14", "Candidate", "GpkgError", "LogError", "MapError", "NuPlanImportError", "NuPlanImportReport",
    "NuPlanLog", "NuPlanMap", "build_world_scene", "convert_log_scenarios", "find_candidates", "find_db_files",
    "import_nuplan", "load_map", "map_gpkg_path", "parse_gpkg_geom", "parse_gpkg_header", "parse_types",
    "present_frame", "quaternion_yaw", "read_log", "read_map", "scenario_frames", "select_scenarios",
]
