"""The live service: runner (asyncio around the core: BaseService, Service, FleetService --
links, supervision, streams, lag, exit actions, records) and commands (`run` and `demo`)."""
