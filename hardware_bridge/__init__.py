"""The hardware bridge (issue 6): the rig (TwinCAT over ADS, or a faithful emulator) on Eclipse Zenoh.

`protocol` is the versioned binary wire format (PROTOCOL.md), `emulator` the rig emulator (the nonlinear model
in real time with the rig's sensors), `twincat` the ADS backend, `bridge` the process `umm bridge` runs.
"""
