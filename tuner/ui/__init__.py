"""The browser gait tuner (viser): ``tuner.ui.app.serve(host, port, gaits_dir, recording)``.

Modules: app (serve + wiring), panels (controls, verdict), worker (debounced newest-wins background
evaluation), robust (the perturbation set in a low-priority child process), trials (evaluation,
history, atomic save/load of accepted gaits), scene (3D mirror + overlays), plots (uPlot charts),
playback (replay, clock and the paced presenter thread). Imported lazily by the CLI, so ``import
tuner.ui`` stays cheap.
"""
