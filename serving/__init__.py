"""The localization service (Ray Serve): `config` (ServeConfig, the Serve config file), `codec`
(the binary features encoding and JSON results), `maps` (what a replica loads), `app` (the
deployment and its FastAPI ingress), `client` (LocalizationClient). Import the submodules;
this package imports nothing heavy itself."""
