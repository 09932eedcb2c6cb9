"""The browser operator console of `umm serve` (issue 5): viser scene, live plots, operating, the model lab.

`web.console.Console` is started by the service's lifespan (server/app.py). Modules: geometry (the rig as
drawn, pure numpy), scene (viser nodes), plots (live uPlot charts), lease (a browser's token and control
lease), operate (the Operate tab), lab_tab (the Lab tab), console (layout and the update thread).
"""
