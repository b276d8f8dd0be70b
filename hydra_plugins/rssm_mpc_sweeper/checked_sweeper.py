"""``hydra/sweeper=checked``: Hydra's basic sweeper (a grid of every combination), plus:

- every cell's config is composed and handed to a ``check`` function before the first cell
  runs, so a bad value anywhere in the grid stops the sweep before any work is done;
- ``extra_cells``: cells added to the grid, for comparisons a grid cannot express
  (a random-shooting baseline beside a sweep over CEM iterations);
- a grid with no cells (``planner.horizon=range(1,1)``) is an error, not a silent no-op;
- a sweep never writes into a directory that already holds something (``fresh_dir``), unless
  ``resume=auto`` (the rerun of an interrupted sweep: each cell continues or skips its own work).

Hydra finds plugins in the ``hydra_plugins`` namespace package; this module imports only
Hydra, because every Hydra application imports it while scanning for plugins.
"""

from dataclasses import dataclass, field
from pathlib import Path
from typing import Dict, List, Optional

from hydra._internal.core_plugins.basic_sweeper import BasicSweeper
from hydra.core.config_store import ConfigStore
from hydra.core.override_parser.overrides_parser import OverridesParser
from hydra.utils import get_method


@dataclass
class CheckedSweeperConf:
    _target_: str = "hydra_plugins.rssm_mpc_sweeper.checked_sweeper.CheckedSweeper"
    max_batch_size: Optional[int] = None
    # The grid: setting -> comma-separated values; the command line adds to it and wins.
    params: Optional[Dict[str, str]] = None
    # More cells, each a list of overrides applied on top of the sweep's fixed settings (not the grid's).
    extra_cells: List[List[str]] = field(default_factory=list)
    # Dotted path of a function called with each cell's composed config; it raises on a bad setting.
    check: Optional[str] = None
    # Refuse a hydra.sweep.dir that already holds files.
    fresh_dir: bool = True


ConfigStore.instance().store(group="hydra/sweeper", name="checked", node=CheckedSweeperConf, provider="rssm_mpc")


class CheckedSweeper(BasicSweeper):
    """A :class:`BasicSweeper` that checks every cell up front and can add cells to the grid."""

    def __init__(
        self,
        max_batch_size: Optional[int] = None,
        params: Optional[Dict[str, str]] = None,
        extra_cells: Optional[List[List[str]]] = None,
        check: Optional[str] = None,
        fresh_dir: bool = True,
    ) -> None:
        super().__init__(max_batch_size=max_batch_size, params=params)
        self.extra_cells = [list(cell) for cell in (extra_cells or [])]
        self.check = check
        self.fresh_dir = fresh_dir

    def split_arguments(self, overrides, max_batch_size):  # type: ignore[override]
        # Called by BasicSweeper.sweep before it creates the sweep directory or launches anything.
        for override in overrides:
            if override.is_sweep_override() and override.is_discrete_sweep():
                if not list(override.sweep_string_iterator()):
                    raise ValueError(
                        f"the sweep has no cells: {override.input_line} gives {override.get_key_element()} no values"
                    )
        cells = [cell for batch in BasicSweeper.split_arguments(overrides, None) for cell in batch]
        if self.extra_cells:
            fixed = [o for o in overrides if not o.is_sweep_override()]
            cells += [self._extra_cell(fixed, extra) for extra in self.extra_cells]
        if not cells:
            raise ValueError("the sweep has no cells")
        self._check_sweep_dir()
        self._check_cells(cells)
        size = len(cells) if max_batch_size in (None, -1) else max_batch_size
        return [cells[i : i + size] for i in range(0, len(cells), size)]

    def _extra_cell(self, fixed, extra: List[str]) -> List[str]:
        parser = OverridesParser.create(config_loader=self.hydra_context.config_loader)
        extra_overrides = parser.parse_overrides(extra)
        for override in extra_overrides:
            if override.is_sweep_override():
                raise ValueError(
                    f"hydra.sweeper.extra_cells: {override.input_line!r} is a sweep; give one value per cell"
                )
        # The grid's own axes stay out of an extra cell even when the command line narrows one to a
        # single value: the extra cell is beside the grid, not one of its points.
        dropped = {o.get_key_element() for o in extra_overrides} | set(self.params)
        kept = [
            f"{o.get_key_element()}={o.get_value_element_as_str()}" for o in fixed if o.get_key_element() not in dropped
        ]
        return kept + list(extra)

    def _check_sweep_dir(self) -> None:
        sweep_dir = Path(str(self.config.hydra.sweep.dir))
        if self.config.get("resume") == "auto":
            return  # a rerun that finishes the sweep's missing cells (each cell continues or skips its own)
        if self.fresh_dir and sweep_dir.is_dir() and any(sweep_dir.iterdir()):
            raise FileExistsError(
                f"hydra.sweep.dir={sweep_dir} already holds files; a sweep writes only into a new directory "
                "(resume=auto finishes the missing cells of an interrupted sweep)"
            )

    def _check_cells(self, cells: List[List[str]]) -> None:
        check = get_method(self.check) if self.check else None
        loader = self.hydra_context.config_loader
        for overrides in cells:
            cfg = loader.load_sweep_config(master_config=self.config, sweep_overrides=list(overrides))
            if check is not None:
                try:
                    check(cfg)
                except (ValueError, FileNotFoundError, FileExistsError) as err:
                    raise type(err)(f"cell [{' '.join(overrides)}]: {err}") from err
