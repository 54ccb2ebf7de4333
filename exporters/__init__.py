"""Exporters: separate services that turn published socnav results into Prometheus metrics and fleet logs.

They subscribe to the wire keys only (`socnav_stream.wire`, `socnav_stream.bus`) and never import the
aggregator or the worker, so each runs as its own process next to any deployment of those services.
Import the exporter classes from their modules (`exporters.prometheus`, `exporters.fleet_log`): this
package stays import-light so `exporters.cli` can be wired into the `socnav` command cheaply.
"""
