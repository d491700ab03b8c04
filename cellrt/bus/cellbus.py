"""The bus of one launched cell: where it is and how each process joins it.

Two setups, the same for every launcher (`cellrt dry-run`, `run`, `resume`, `fake-cell up`):

- the default one-host bus: a router on a loopback port and per-node credentials made now
  (`cellrt.bus.authority.CellCredentials`); each child gets `--bus-config <its own file>`;
- a cell file (`--bus-config FILE`, e.g. plans/cell-tls.json5): every process gets that file, the
  router with role router, each node with its own name (`{node}` picks its certificate).

Either way a child is started with `args(node)` and the launcher's own sessions use
`config(node)`: there is no third, unauthenticated path a launcher could fall back to.
`cellrt run --bus ENDPOINT` joins a router that already runs (`join`): with the credentials of
the cell whose launcher started it, or plainly when it is a router started without a config.
"""

from __future__ import annotations

from dataclasses import dataclass
from pathlib import Path

from cellrt.bus.authority import CellCredentials, Role
from cellrt.bus.session import BusConfig
from cellrt.launch import free_endpoint


@dataclass
class CellBus:
    cell_id: str
    endpoint: str
    credentials: CellCredentials | None = None
    cell_file: Path | None = None
    owned: bool = True  # the credentials are this launcher's: removed on close

    @classmethod
    def join(cls, cell_id: str, endpoint: str) -> CellBus:
        """A router that runs already, at `endpoint`."""
        from cellrt.bus import authority

        cells = authority.running_cells(cell_id, endpoint)
        if not cells:
            return cls(cell_id, endpoint, owned=False)
        d = cells[0][0]
        nodes = tuple(f.name.removesuffix(".json5") for f in d.glob("*.json5") if f.name != "router.json5")
        return cls(cell_id, endpoint, CellCredentials(d, cell_id, endpoint, nodes), owned=False)

    @classmethod
    def open(cls, cell_id: str, endpoint: str | None = None, bus_config: str | Path | None = None,
             roles: dict[str, Role] | None = None) -> CellBus:
        """The default bus (fresh credentials; `endpoint` or a free loopback port; `roles`, default
        cellrt.bus.authority.ROLES) or the cell file's."""
        if bus_config is not None:
            path = Path(bus_config)
            router = BusConfig.from_file(path, role="router")  # checked now: bad input before anything starts
            BusConfig.from_file(path).to_zenoh("runtime")
            return cls(cell_id, router.listen[0], cell_file=path)
        ep = endpoint or free_endpoint()
        return cls(cell_id, ep, credentials=CellCredentials.create(cell_id, ep, roles))

    def _file(self, node: str) -> Path:
        if self.cell_file is not None:
            return self.cell_file
        assert self.credentials is not None
        return self.credentials.router_config if node == "router" else self.credentials.config(node)

    @property
    def plain(self) -> bool:
        return self.credentials is None and self.cell_file is None

    def args(self, node: str) -> list[str]:
        """The bus arguments of a child process that joins as `node` (`router` for the router)."""
        if self.plain:
            return ["--bus", self.endpoint]
        return ["--bus-config", str(self._file(node))]

    def config(self, node: str) -> BusConfig:
        """The bus config of a session this process opens as `node`."""
        if self.plain:
            return BusConfig.router(self.endpoint) if node == "router" else BusConfig.client(self.endpoint)
        return BusConfig.from_file(self._file(node), role="router" if node == "router" else "client")

    @property
    def connect_endpoint(self) -> str:
        """Where the nodes connect (a TLS cell's router address, or the loopback port)."""
        return BusConfig.from_file(self._file("launcher")).connect[0] if self.cell_file else self.endpoint

    def close(self) -> None:
        if self.credentials is not None and self.owned:
            self.credentials.remove()

    def __enter__(self) -> CellBus:
        return self

    def __exit__(self, *exc: object) -> None:
        self.close()
