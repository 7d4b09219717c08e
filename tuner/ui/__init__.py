"""The browser gait tuner (viser): ``tuner.ui.app.serve(host, port, gaits_dir, recording)``.

Modules: app (serve + wiring to :mod:`tuner.evaluation`), panels (controls, verdict), worker
(debounced newest-wins background evaluation), trials (the session's trial history, its labels, the
folder of accepted gaits), scene (3D mirror + overlays), plots (uPlot charts), playback (replay, clock
and the paced presenter thread). The perturbation set runs in :mod:`tuner.sim.variant_runner`.
Imported lazily by the CLI, so ``import tuner.ui`` stays cheap.
"""
