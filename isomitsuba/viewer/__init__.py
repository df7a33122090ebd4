"""``isomitsuba view``: explore a volume's iso-surfaces interactively in a browser.

A local aiohttp server (127.0.0.1 only) renders on the CPU with the project's
integrators and streams the frames over a websocket to a static page (no CDN: every
asset is served from ``static/``). Modules:

- :mod:`.camera`   orbit / pan / zoom camera, as Mitsuba ``to_world`` matrices
- :mod:`.document` the scene as an XML document: what is rendered and what is exported
- :mod:`.session`  one browser tab's scene, live parameters and progressive render
- :mod:`.server`   the web application: page, websocket protocol, downloads

Start it with ``isomitsuba view VOLUME`` or ``isomitsuba view SCENE.xml``
(:func:`.server.main`); ``docs/viewer.md`` describes the page.
"""
