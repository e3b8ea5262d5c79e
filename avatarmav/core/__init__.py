"""What every stage shares: errors, validated configs, files and resources, the camera and geometry
conventions, video I/O, the face mesh, the tracked dataset (the files between capture and avatar) and the image
metrics."""
