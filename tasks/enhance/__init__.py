"""What a depth map makes possible on a photo: haze removal, depth of field, refocusing."""
