"""The live view of a run: a small web page served while the run goes (docs/live.md).

`hub.LiveHub` is what the run writes into (O(1) per trial, never blocking); `server.LiveServer` serves the page
and pushes the hub's news to every open page over server-sent events, from its own thread; `bus.BusWatcher`
fills a hub from what a distributed run publishes on Zenoh (for `falconet run --live` in distributed mode and
for `falconet watch`); `session.live_view` ties them to the command line.
"""
